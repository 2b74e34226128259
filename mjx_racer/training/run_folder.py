"""The run folder (host code): config.json, the checkpoint, best.npz, and whether they fit this run.

    RUN/config.json      the resolved config, the track's JSON and the preset name (run_record)
    RUN/checkpoint.npz   the whole Carry of every seed at the last checkpoint (checkpoint.save)
    RUN/best.npz         each seed's train state at its best evaluation so far (BestKeeper)
    RUN/metrics.csv      one row per seed and logged chunk (logger.Logger)

Every file is replaced atomically (checkpoint.write_atomic). Under jax.distributed every
process calls these alike and only process 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from mjx_racer.training import checkpoint, config as config_lib
from mjx_racer.training.carry import Carry

if TYPE_CHECKING:
  from mjx_racer.training.trainer import Trainer

CONFIG_FILENAME = "config.json"
"""The run's configuration record (config_lib.run_record)."""


def read_record(run_dir: str) -> dict:
  """RUN/config.json as it was written (JSON); ValueError if the folder is not a run or the file not JSON."""
  path = os.path.join(run_dir, CONFIG_FILENAME)
  if not os.path.isfile(path):
    raise ValueError(
      f"{run_dir}: not a training run (no {CONFIG_FILENAME}); give a folder written by `mjx-racer train --out`"
    )
  try:
    with open(path, "rb") as f:
      return json.loads(f.read().decode())
  except ValueError as e:
    raise ValueError(f"{path}: not a valid run configuration ({e})") from None


def read_run(run_dir: str) -> tuple:
  """(TrainConfig, track JSON dict, preset name) of a run folder; ValueError if it is not a run."""
  path, record = os.path.join(run_dir, CONFIG_FILENAME), read_record(run_dir)
  try:
    config, track_json = config_lib.from_record(record)
    return config, track_json, str(record.get("preset", ""))
  except KeyError as e:
    raise ValueError(f"{path}: not a valid run configuration (missing key {e})") from None
  except (ValueError, TypeError, AttributeError) as e:
    raise ValueError(f"{path}: not a valid run configuration ({e})") from None


def write_record(run_dir: str, record: dict) -> None:
  """Replaces RUN/config.json atomically with `record` (config_lib.run_record)."""
  text = json.dumps(record, indent=1).encode()
  checkpoint.write_atomic(os.path.join(run_dir, CONFIG_FILENAME), lambda f: f.write(text))


def checkpoint_meta(config, track_json: dict) -> dict:
  """Manifest entries a checkpoint must match to be resumed or loaded (most telling first)."""
  return dict(
    sensors=list(config.sensors),
    algo=config.agent.algo,
    dropout=config.agent.dropout,
    seeds=config.seeds,
    num_envs=config.num_envs,
    config=dict(config_lib.to_dict(config), steps=None),
    config_hash=config_lib.config_hash(config, track_json),
  )


def _first_difference(saved, ours, prefix: str = "") -> tuple | None:
  """(field path, saved value, our value) of the first differing config field, or None."""
  for key in ours:
    a, b = saved.get(key), ours[key]
    if isinstance(a, dict) and isinstance(b, dict):
      found = _first_difference(a, b, f"{prefix}{key}.")
      if found:
        return found
    elif a != b:
      return f"{prefix}{key}", a, b
  return None


def _check_compatible(path: str, saved: dict, meta: dict) -> None:
  """ValueError naming the first setting in which the checkpoint's run differs from this run."""
  found = next(
    (
      (k, saved[k], meta[k])
      for k in ("sensors", "algo", "dropout", "seeds", "num_envs")
      if k in saved and saved[k] != meta[k]
    ),
    None,
  )
  if found is None and isinstance(saved.get("config"), dict):
    found = _first_difference(saved["config"], meta["config"])
  if found is None and saved.get("config_hash") != meta["config_hash"]:
    found = ("track or configuration hash", saved.get("config_hash"), meta["config_hash"])
  if found is not None:
    key, theirs, ours = found
    raise ValueError(
      f"{path}: checkpoint was made with {key}={theirs!r} but this run has {key}={ours!r}; "
      "a checkpoint only continues the run that wrote it (same sensors, architecture and settings)"
    )


def carry_shapes(trainer: Trainer, config) -> Carry:
  """The run's whole Carry as shapes (nothing allocated)."""
  return jax.eval_shape(trainer.init, jax.ShapeDtypeStruct((config.seeds, 2), jnp.uint32))


def restore(trainer: Trainer, config, ckpt_path: str, meta: dict) -> tuple:
  """(carry, chunks done, logger state) from the run's checkpoint; ValueError if it cannot continue."""
  saved = checkpoint.read_manifest(ckpt_path)["meta"]
  _check_compatible(ckpt_path, saved, meta)
  done, total = saved.get("chunks_done"), config_lib.num_chunks(config)
  if not isinstance(done, int) or isinstance(done, bool) or done < 0:
    raise ValueError(f"{ckpt_path}: corrupted checkpoint manifest (chunks_done={done!r})")
  if done > total:
    raise ValueError(f"steps must be >= the {saved.get('env_steps')} env steps this run has done, got {config.steps}")
  tree, saved = checkpoint.load(ckpt_path, carry_shapes(trainer, config))
  return jax.device_put(tree, trainer.layout.shardings()), done, saved.get("logger")


def with_best_train_state(trainer: Trainer, config, carry: Carry, best_path: str) -> Carry:
  """carry with each seed's train state replaced by the one of its best training evaluation
  (RUN/best.npz, which process 0 writes and every process reads), placed as the carry's;
  ValueError when there is none yet."""
  if not os.path.isfile(best_path):
    raise ValueError(f"{best_path}: no best evaluation to distil from (the run has not evaluated yet)")
  template = carry_shapes(trainer, config).train_state
  tree, _ = checkpoint.load(best_path, template)
  return dataclasses.replace(carry, train_state=jax.device_put(tree, trainer.layout.shardings().train_state))


class CheckpointWriter:
  """Host only: writes RUN/checkpoint.npz in a background thread, one write at a time.

  `save` copies the carry to host memory before it returns, so that the next chunk may reuse its
  device buffers; hashing and writing the file (about 3 s for the 0.8 GB replay ring of a camera
  run on a 2-core machine) then overlap training. A failed write raises its OSError (which says
  that the previous checkpoint is kept) from the next `check`, `save` or `wait`. Under
  jax.distributed every process gathers the whole carry (a collective) and process 0 writes it.
  """

  def __init__(self, path: str):
    self.path = path
    self._thread: threading.Thread | None = None
    self._error: BaseException | None = None

  def save(self, carry: Carry, meta: dict) -> None:
    """Waits for the previous write (raising its error), then starts writing `carry` with `meta`."""
    self.wait()
    if jax.process_count() > 1:
      carry = multihost_utils.process_allgather(carry, tiled=True)
    if jax.process_index() != 0:
      return
    host = jax.tree_util.tree_map(np.array, carry)  # copies: the device buffers may be donated next
    self._thread = threading.Thread(target=self._write, args=(host, meta), name="checkpoint-writer")
    self._thread.start()

  def _write(self, tree, meta: dict) -> None:
    try:
      _write(self.path, tree, meta, "checkpoint")
    except BaseException as e:  # noqa: BLE001 - raised in the host loop's thread by wait()
      self._error = e

  def check(self) -> None:
    """Raises the error of a write that has finished; does not wait for one still running."""
    if self._thread is not None and not self._thread.is_alive():
      self.wait()

  def wait(self) -> None:
    """Waits until the last checkpoint is on disk; raises its write's error."""
    if self._thread is not None:
      self._thread.join()
      self._thread = None
    error, self._error = self._error, None
    if error is not None:
      raise error


def save_checkpoint(ckpt_path: str, carry: Carry, meta: dict) -> None:
  """CheckpointWriter's save and wait: the checkpoint is on disk when it returns."""
  writer = CheckpointWriter(ckpt_path)
  writer.save(carry, meta)
  writer.wait()


def _write(path: str, tree, meta: dict, what: str) -> None:
  """checkpoint.save; an OSError (disk full, folder gone or read-only) says what was kept."""
  try:
    checkpoint.save(path, tree, meta)
  except OSError as e:
    raise OSError(e.errno, f"{e.strerror or e}; the {what} was not written and the previous one is kept", path) from e


def eval_rank(result: dict) -> tuple:
  """How best.npz ranks one seed's evaluations (higher is better): the most laps, and among equal
  laps the highest return (a slow lap beats a fast crash). `result`: eval_laps (absent in records
  older than it: 0) and eval_return."""
  return float(result.get("eval_laps", 0.0)), float(result["eval_return"])


class BestKeeper:
  """Host only: RUN/best.npz holds, per seed, the train state of its best evaluation so far, by
  eval_rank.

  The last checkpoint is where training stopped; this one is the policy that drove best in the
  deterministic evaluation (eval_episodes episodes, ranked by their means; `load_policy(RUN,
  which="best")`). Its manifest lists, per seed, the evaluation it won with. Every process calls
  `add` alike (the gather is a collective); process 0 writes.
  """

  def __init__(self, run_dir: str, meta: dict, seeds: int, resume: bool):
    self.path, self.meta, self.tree = os.path.join(run_dir, checkpoint.BEST_FILENAME), meta, None
    self.best = [None] * seeds
    if resume and os.path.isfile(self.path):
      saved = checkpoint.read_manifest(self.path)["meta"]
      if saved.get("config_hash") == meta["config_hash"] and len(saved.get("best", [])) == seeds:
        self.best = saved["best"]

  def add(self, result: dict, train_state, env_steps: int) -> None:
    laps = np.asarray(result.get("eval_laps", np.zeros_like(result["eval_return"])), np.float64)
    scores = np.asarray(result["eval_return"], np.float64)
    better = np.array(
      [
        b is None or eval_rank(dict(eval_laps=l, eval_return=s)) > eval_rank(b)
        for l, s, b in zip(laps, scores, self.best)
      ]
    )
    if jax.process_count() > 1:  # process 0's file decides; the others join the gather
      better = np.asarray(multihost_utils.broadcast_one_to_all(better))
    if not better.any():
      return
    if jax.process_count() > 1:
      train_state = multihost_utils.process_allgather(train_state, tiled=True)
    if jax.process_index() != 0:
      return
    current = jax.device_get(train_state)
    if self.tree is None and not better.all():
      self.tree = checkpoint.load(self.path, current)[0]  # resumed run: the other seeds' best so far
    pick = lambda new, old: np.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
    self.tree = current if self.tree is None else jax.tree_util.tree_map(pick, current, self.tree)
    for k in np.flatnonzero(better):
      self.best[k] = dict(env_steps=int(env_steps), **{n: float(np.asarray(v)[k]) for n, v in result.items()})
    _write(self.path, self.tree, dict(self.meta, best=self.best), "best checkpoint")

  def evaluations_since_best(self, env_steps: int, eval_every: int) -> int:
    """How many evaluations ago, at env_steps, the youngest of the seeds' bests was made; 0 while a
    seed's best has not driven a lap (stop_patience waits for a policy that laps)."""
    return min(
      (env_steps - b["env_steps"]) // eval_every if b is not None and b.get("eval_laps", 0) > 0 else 0
      for b in self.best
    )

  def summary(self) -> list:
    """One line per evaluated seed: its best evaluation and where it is kept."""
    return [
      f"best evaluation of seed {k}: {b['eval_laps']:g} laps, lap time {b['eval_lap_time']:.1f} s, "
      f"{b['eval_progress']:,.0f} m, score {b['eval_return']:,.0f} at {b['env_steps']:,} env steps "
      f"-> {self.path} (--checkpoint best)"
      for k, b in enumerate(self.best)
      if b is not None
    ]
