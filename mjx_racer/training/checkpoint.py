"""Checkpoints as one .npz file: the flattened pytree leaves plus a JSON manifest (host code).

Layout of RUN/checkpoint.npz (no pickle anywhere):

  leaf_00000 ... leaf_NNNNN   the pytree leaves in jax.tree_util flatten order
  __manifest__                uint8 bytes of a JSON object:
      format, paths (jax.tree_util.keystr of every leaf), shapes, dtypes,
      sha256 of every leaf's bytes, and the caller's `meta` (config hash,
      sensors, algo, chunk counter, logger position, ...)

Writing is atomic (`write_atomic`, also used for RUN/config.json and
metrics.csv): the file is written to a temporary name in the same folder,
flushed and fsynced, then os.replace'd over the old one and the folder fsynced.
A crash (SIGKILL included) leaves either the old or the new checkpoint, plus at
worst a stray `.checkpoint-*.tmp` that `load` never reads and the next
successful save removes. A failed write (disk full) removes its temporary file
and keeps the old checkpoint. Loading checks the tree structure against a
template (built with jax.eval_shape, nothing allocated) and every leaf's hash,
and raises ValueError on any mismatch or damaged file.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import struct
import tempfile
import zipfile
import zlib
from typing import Callable

import jax
import numpy as np

FORMAT = "mjx_racer.checkpoint/1"
FILENAME = "checkpoint.npz"
BEST_FILENAME = "best.npz"
"""The train state of each seed's best evaluation so far (run_folder.BestKeeper keeps it)."""
MANIFEST = "__manifest__"


class _Mismatch(ValueError):
  """A readable leaf that is not what this run needs (kept apart from damaged-file errors)."""


def _paths(tree) -> list:
  return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _digest(x: np.ndarray) -> str:
  """sha256 of the array's C-order bytes, read in place (no copy of a large replay leaf)."""
  return hashlib.sha256(np.ascontiguousarray(x).reshape(-1).view(np.uint8)).hexdigest()


def write_atomic(path: str, write: Callable) -> None:
  """Replaces `path` atomically with what `write(binary file)` writes; the old file is kept on failure.

  Args:
    path: target file.
    write: called once with a binary file object open on a temporary file in the same folder.
  """
  folder = os.path.dirname(os.path.abspath(path))
  stem = os.path.splitext(os.path.basename(path))[0]
  fd, tmp = tempfile.mkstemp(prefix=f".{stem}-", suffix=".tmp", dir=folder)
  try:
    with os.fdopen(fd, "wb") as f:
      write(f)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  dir_fd = os.open(folder, os.O_RDONLY)
  try:
    os.fsync(dir_fd)
  finally:
    os.close(dir_fd)


def save(path: str, tree, meta: dict) -> None:
  """Writes `tree` (any pytree of arrays) and `meta` (JSON-able) atomically to `path`.

  Temporary files left in the folder by an earlier killed save are removed afterwards.

  Args:
    path: target file, e.g. RUN/checkpoint.npz.
    tree: pytree whose leaves are arrays (device arrays are fetched).
    meta: JSON-able dict stored in the manifest.
  """
  leaves = [np.asarray(x) for x in jax.device_get(jax.tree_util.tree_leaves(tree))]
  manifest = dict(
    format=FORMAT,
    paths=_paths(tree),
    shapes=[list(x.shape) for x in leaves],
    dtypes=[x.dtype.str for x in leaves],
    sha256=[_digest(x) for x in leaves],
    meta=meta,
  )
  arrays = {f"leaf_{i:05d}": x for i, x in enumerate(leaves)}
  arrays[MANIFEST] = np.frombuffer(json.dumps(manifest).encode(), np.uint8)
  write_atomic(path, lambda f: np.savez(f, **arrays))
  stem = os.path.splitext(os.path.basename(path))[0]
  for stale in glob.glob(os.path.join(glob.escape(os.path.dirname(os.path.abspath(path))), f".{stem}-*.tmp")):
    os.unlink(stale)


_DAMAGED = (
  zipfile.BadZipFile,
  KeyError,
  OSError,
  EOFError,
  ValueError,
  UnicodeDecodeError,
  struct.error,
  zlib.error,
  TypeError,
  AttributeError,
  IndexError,
  NotImplementedError,
  RuntimeError,
)
"""What numpy / zipfile / json raise on a damaged file (a missing file is checked first)."""

_HINT = "restore a good checkpoint.npz or start a new run with another --out"


def read_manifest(path: str) -> dict:
  """The manifest of a checkpoint file; ValueError if missing or unreadable."""
  if not os.path.isfile(path):
    raise ValueError(f"{path}: no checkpoint (the run has not written one yet)")
  try:
    with np.load(path, allow_pickle=False) as data:
      manifest = json.loads(bytes(data[MANIFEST]).decode())
    fmt = manifest.get("format")
  except _DAMAGED as e:
    raise ValueError(f"{path}: corrupted or truncated checkpoint ({type(e).__name__}: {e}); {_HINT}") from None
  if fmt != FORMAT:
    raise ValueError(f"{path}: not an mjx_racer checkpoint (format {fmt!r}, expected {FORMAT!r}); {_HINT}")
  fields = ("paths", "shapes", "dtypes", "sha256", "meta")
  if (
    not all(isinstance(manifest.get(k), dict if k == "meta" else list) for k in fields)
    or len({len(manifest[k]) for k in fields[:4]}) != 1
  ):
    raise ValueError(f"{path}: corrupted checkpoint manifest (needs {', '.join(fields)}); {_HINT}")
  return manifest


def load(path: str, template, expect: dict | None = None, prefix: str | None = None):
  """Reads a checkpoint into the structure of `template`.

  Args:
    path: checkpoint file.
    template: pytree with the expected structure; leaves may be jax.ShapeDtypeStruct.
    expect: meta entries that must match (e.g. sensors, algo, config_hash); a
      mismatch raises ValueError naming the entry.
    prefix: only leaves whose path starts with this are read (e.g. '.train_state');
      the template is then the sub-tree at that path.

  Returns:
    (tree with numpy leaves, meta dict).
  """
  manifest = read_manifest(path)
  meta = manifest["meta"]
  for key, want in (expect or {}).items():
    if meta.get(key) != want:
      raise ValueError(
        f"{path}: checkpoint has {key}={meta.get(key)!r} but this run needs {want!r} "
        "(a checkpoint from another configuration, architecture or sensor set)"
      )
  index = {p: i for i, p in enumerate(manifest["paths"])}
  paths = [(prefix or "") + p for p in _paths(template)]
  specs = jax.tree_util.tree_leaves(template)
  missing = [p for p in paths if p not in index]
  if missing or (prefix is None and len(paths) != len(index)):
    what = f"lacks {missing[0]}" if missing else f"has {len(index)} leaves, expected {len(paths)}"
    raise ValueError(
      f"{path}: checkpoint structure differs from this run's ({what}); it comes from another architecture or sensor set"
    )
  leaves = []
  try:
    with np.load(path, allow_pickle=False) as data:
      for p, spec in zip(paths, specs):
        i = index[p]
        x = data[f"leaf_{i:05d}"]
        if tuple(x.shape) != tuple(spec.shape) or x.dtype != np.dtype(spec.dtype):
          raise _Mismatch(
            f"{path}: leaf {p} is {x.dtype}{list(x.shape)}, this run needs "
            f"{np.dtype(spec.dtype)}{list(spec.shape)} (another architecture or sensor set)"
          )
        if _digest(x) != manifest["sha256"][i]:
          raise _Mismatch(f"{path}: leaf {p} fails its checksum (corrupted checkpoint); {_HINT}")
        leaves.append(x)
  except _Mismatch:
    raise
  except _DAMAGED as e:
    raise ValueError(f"{path}: corrupted or truncated checkpoint ({type(e).__name__}: {e}); {_HINT}") from None
  return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves), meta
