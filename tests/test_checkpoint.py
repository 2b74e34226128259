"""Tests for mjx_racer.training.checkpoint: exact round trip, atomic writes, damaged and foreign files."""

import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.training import checkpoint


def _tree(scale=1.0):
  return {
    "params": {"w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3) * scale, "b": jnp.zeros(3)},
    "frames": jnp.full((4, 8, 8, 3), 7, jnp.uint8),
    "done": jnp.array([True, False]),
    "step": jnp.int32(5),
    "key": jax.random.PRNGKey(3),
  }


def _spec(tree):
  return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def test_round_trip_keeps_values_and_dtypes(tmp_path):
  path = str(tmp_path / "c.npz")
  tree = _tree()
  checkpoint.save(path, tree, {"sensors": ["physical"], "chunks_done": 3})
  loaded, meta = checkpoint.load(path, _spec(tree), expect={"sensors": ["physical"]})
  assert meta["chunks_done"] == 3
  for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(loaded)):
    assert np.asarray(a).dtype == b.dtype
    np.testing.assert_array_equal(np.asarray(a), b)


def test_prefix_reads_a_sub_tree(tmp_path):
  path = str(tmp_path / "c.npz")
  tree = _tree(2.0)
  checkpoint.save(path, tree, {})
  params, _ = checkpoint.load(path, _spec(tree["params"]), prefix="['params']")
  np.testing.assert_array_equal(params["w"], np.asarray(tree["params"]["w"]))


def test_leftover_temp_file_is_ignored_and_failed_save_keeps_old(tmp_path, monkeypatch):
  path = str(tmp_path / "c.npz")
  checkpoint.save(path, _tree(1.0), {"n": 1})
  (tmp_path / ".checkpoint-crashed.tmp").write_bytes(b"PK\x03\x04 half written")

  def boom(f, **arrays):
    f.write(b"partial")
    raise OSError("disk full")

  monkeypatch.setattr(np, "savez", boom)
  with pytest.raises(OSError):
    checkpoint.save(path, _tree(9.0), {"n": 2})
  monkeypatch.undo()
  loaded, meta = checkpoint.load(path, _spec(_tree()))
  assert meta["n"] == 1
  np.testing.assert_array_equal(loaded["params"]["w"], np.asarray(_tree(1.0)["params"]["w"]))
  assert sorted(os.listdir(tmp_path)) == [".checkpoint-crashed.tmp", "c.npz"]


def test_truncated_file_raises_value_error(tmp_path):
  path = str(tmp_path / "c.npz")
  checkpoint.save(path, _tree(), {})
  data = open(path, "rb").read()
  open(path, "wb").write(data[: len(data) // 2])
  with pytest.raises(ValueError, match="corrupted or truncated"):
    checkpoint.load(path, _spec(_tree()))


def test_flipped_byte_raises_value_error(tmp_path):
  path = str(tmp_path / "c.npz")
  tree = {"w": jnp.zeros((4096,), jnp.float32)}
  checkpoint.save(path, tree, {})
  data = bytearray(open(path, "rb").read())
  data[1000] ^= 0xFF  # inside the leaf's (stored, uncompressed) bytes
  open(path, "wb").write(bytes(data))
  with pytest.raises(ValueError, match="corrupt"):
    checkpoint.load(path, _spec(tree))


def test_other_architecture_or_sensors_raise_value_error(tmp_path):
  path = str(tmp_path / "c.npz")
  checkpoint.save(path, _tree(), {"sensors": ["physical", "laser"]})
  with pytest.raises(ValueError, match="sensors"):
    checkpoint.load(path, _spec(_tree()), expect={"sensors": ["physical", "laser", "camera"]})
  wider = dict(_tree(), params={"w": jnp.zeros((2, 4)), "b": jnp.zeros(3)})
  with pytest.raises(ValueError, match="architecture"):
    checkpoint.load(path, _spec(wider))
  extra = dict(_tree(), more=jnp.zeros(2))
  with pytest.raises(ValueError, match="architecture"):
    checkpoint.load(path, _spec(extra))


def test_missing_or_foreign_file(tmp_path):
  with pytest.raises(ValueError, match="no checkpoint"):
    checkpoint.read_manifest(str(tmp_path / "none.npz"))
  path = str(tmp_path / "x.npz")
  np.savez(path, a=np.zeros(3))
  with pytest.raises(ValueError, match="corrupted|not an mjx_racer"):
    checkpoint.read_manifest(path)


def test_any_truncation_or_flipped_byte_is_a_value_error_or_the_exact_tree(tmp_path):
  """Damage anywhere in the file: ValueError, or (zip bytes nothing reads) the saved values."""
  path = str(tmp_path / "c.npz")
  tree = {"w": jnp.arange(64, dtype=jnp.float32), "frames": jnp.ones((2, 3), jnp.uint8)}
  checkpoint.save(path, tree, {"n": 1})
  good = open(path, "rb").read()
  damaged = [good[:n] for n in range(0, len(good), 5)]
  damaged += [good[:i] + bytes([good[i] ^ 0xFF]) + good[i + 1 :] for i in range(len(good))]
  for data in damaged:
    open(path, "wb").write(data)
    try:
      loaded, _ = checkpoint.load(path, _spec(tree))
    except ValueError:
      continue
    np.testing.assert_array_equal(loaded["w"], np.asarray(tree["w"]))
    np.testing.assert_array_equal(loaded["frames"], np.asarray(tree["frames"]))


def test_successful_save_removes_temp_files_of_a_killed_save(tmp_path):
  path = str(tmp_path / "checkpoint.npz")
  (tmp_path / ".checkpoint-killed.tmp").write_bytes(b"PK\x03\x04 half written")
  (tmp_path / ".config-other.tmp").write_bytes(b"not ours")
  checkpoint.save(path, _tree(), {})
  assert sorted(os.listdir(tmp_path)) == [".config-other.tmp", "checkpoint.npz"]


def test_saving_a_large_leaf_does_not_copy_it(tmp_path):
  """The replay ring is most of a checkpoint: saving it must not hold a second copy (hashing or writing)."""
  import hashlib
  import tracemalloc

  frames = np.random.default_rng(0).integers(0, 255, (128, 1024, 1024), dtype=np.uint8)  # 128 MiB
  path = str(tmp_path / "c.npz")
  tracemalloc.start()
  try:
    checkpoint.save(path, {"frames": frames}, {})
    _, peak = tracemalloc.get_traced_memory()
  finally:
    tracemalloc.stop()
  assert peak < frames.nbytes / 4, f"saving allocated {peak / 2**20:.0f} MiB for a {frames.nbytes / 2**20:.0f} MiB leaf"
  manifest = checkpoint.read_manifest(path)
  assert manifest["sha256"] == [hashlib.sha256(frames.tobytes()).hexdigest()]  # the same digest as before
  loaded, _ = checkpoint.load(path, {"frames": jax.ShapeDtypeStruct(frames.shape, frames.dtype)})
  np.testing.assert_array_equal(loaded["frames"], frames)


def test_checkpoint_writer_writes_a_host_copy_and_raises_a_failed_write_later(tmp_path, monkeypatch):
  from mjx_racer.training import run_folder

  path = str(tmp_path / "c.npz")
  writer = run_folder.CheckpointWriter(path)
  tree = _tree(1.0)
  expected = jax.tree_util.tree_map(np.array, tree)  # copies (a view of a buffer would keep jit from donating it)
  donated, real_save = threading.Event(), checkpoint.save

  def save_after_donation(*args):
    donated.wait()
    real_save(*args)

  monkeypatch.setattr(checkpoint, "save", save_after_donation)
  writer.save(tree, {"n": 1})
  try:
    jax.jit(lambda t: jax.tree_util.tree_map(lambda x: x + 1, t), donate_argnums=0)(tree)  # the next chunk's
    deleted = [x.is_deleted() for x in jax.tree_util.tree_leaves(tree)]
  finally:
    donated.set()
  writer.wait()
  assert any(deleted), deleted  # the write read its copy, not these buffers
  monkeypatch.undo()
  loaded, meta = checkpoint.load(path, _spec(expected))
  assert meta["n"] == 1
  for a, b in zip(jax.tree_util.tree_leaves(expected), jax.tree_util.tree_leaves(loaded)):
    np.testing.assert_array_equal(a, b)

  def boom(f, **arrays):
    raise OSError(28, "No space left on device")

  monkeypatch.setattr(np, "savez", boom)
  writer.save(_tree(9.0), {"n": 2})
  with pytest.raises(OSError, match="previous one is kept"):
    writer.wait()
  writer.wait()  # raised once
  monkeypatch.undo()
  assert checkpoint.load(path, _spec(expected))[1]["n"] == 1
  writer.save(_tree(9.0), {"n": 3})
  writer.check()  # a write still running raises nothing; a finished one raises its error, if any
  writer.wait()
  assert checkpoint.load(path, _spec(expected))[1]["n"] == 3
