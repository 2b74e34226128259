"""The host loop of a training run (host code): chunks, checks, logs, evaluations, checkpoints.

    status = run(config, track_json, "runs/default")     # 0 done, 130 after Ctrl-C

Status: `run` returns 0 when training completes and 130 after Ctrl-C (SIGINT),
which finishes the running chunk, writes a checkpoint and exits; `--resume RUN`
continues from it. It raises TrainingDiverged (the CLI: status 3) when a chunk leaves
non-finite parameters or losses: nothing of that chunk is logged or checkpointed.

Faults: a process killed at any moment loses at most the chunks since the last
checkpoint written in full (a background thread writes each one while the next chunks
run): the checkpoint, config.json and the rewritten metrics.csv are replaced atomically.
Under jax.distributed every process runs the same loop and only process 0 writes RUN.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import threading
import time
from typing import Callable

import jax
import numpy as np

from mjx_racer.learn import sensor_dropout
from mjx_racer.training import asynchronous, checkpoint, config as config_lib, distributed, run_folder, teachers
from mjx_racer.training import trainer as trainer_lib
from mjx_racer.training.carry import seed_keys
from mjx_racer.training.logger import Logger
from mjx_racer.training.trainer import Trainer

INTERRUPTED = 130
DIVERGED = 3


class TrainingDiverged(RuntimeError):
  """A chunk produced non-finite parameters or losses; training stopped, the last checkpoint is kept."""


class _SigintFlag:
  """Host only: the first Ctrl-C asks the loop to checkpoint and stop after the running chunk."""

  def __init__(self):
    self.raised = False

  def __enter__(self):
    self._old = signal.signal(signal.SIGINT, self._handle)
    return self

  def _handle(self, signum, frame):
    if self.raised:  # a second Ctrl-C aborts at once
      raise KeyboardInterrupt
    self.raised = True

  def __exit__(self, *exc):
    signal.signal(signal.SIGINT, self._old)


def _check_finite(summary: dict, before: int, after: int, saved: str) -> None:
  """TrainingDiverged when the chunk (env steps before..after) left non-finite parameters or losses."""
  bad = [k for k, v in summary.items() if not k.startswith("episode_") and not np.all(np.isfinite(v))]
  if np.any(np.asarray(summary["train_state_finite"]) < 1):
    bad.insert(0, "parameters")
  if bad:
    raise TrainingDiverged(
      f"training diverged: non-finite {', '.join(bad)} in env steps {before}-{after}; "
      f"stopped without checkpointing, {saved}"
    )


def run(
  config: config_lib.TrainConfig,
  track_json: dict,
  run_dir: str,
  resume: bool = False,
  on_chunk: Callable | None = None,
  record: dict | None = None,
  devices: int | None = None,
) -> int:
  """Trains (or continues) a run in `run_dir`; host code.

  Every input is checked (config, track, checkpoint) before anything is written.

  Args:
    config: validated TrainConfig.
    track_json: the track's JSON dict (recorded in RUN/config.json).
    run_dir: output folder (config.json, metrics.csv, checkpoint.npz, TensorBoard events).
    resume: continue from run_dir/checkpoint.npz, appending to metrics.csv (from the start
      when the run was stopped before its first checkpoint).
    on_chunk: optional hook called with the finished chunk count after each chunk (tests).
    record: written atomically to RUN/config.json once the inputs are checked (the CLI's
      config_lib.run_record, with its preset's name). None: a new run records config_lib.run_record
      with no preset name (so `mjx-racer eval RUN` and load_policy read it); a resume keeps its own.
    devices: D devices to split the envs, replay and minibatch over (None = all; see make_mesh).
      Under jax.distributed every process calls `run` alike and only process 0 writes run_dir.
  Returns:
    0 when all chunks ran, 130 when stopped by SIGINT (a checkpoint was written).
    Raises ValueError for a checkpoint that cannot continue this run or a device count that
    does not divide num_envs and batch_size, TrainingDiverged for non-finite parameters or
    losses, OSError when the run folder cannot be written.
  """
  t0 = time.time()
  if record is None and not resume:
    record = config_lib.run_record(config, track_json, "")
  track_key = json.dumps(track_json, sort_keys=True)
  trainer = (
    trainer_lib.make_trainer(config, track_key)
    if devices is None
    else trainer_lib.make_trainer(config, track_key, devices)
  )
  distributed.connect_processes(trainer.layout.mesh)
  ckpt_path, meta = os.path.join(run_dir, checkpoint.FILENAME), run_folder.checkpoint_meta(config, track_json)
  if resume and os.path.exists(ckpt_path):
    carry, start, log_state = run_folder.restore(trainer, config, ckpt_path, meta)
  else:
    if resume:
      print(f"{ckpt_path}: no checkpoint yet; starting the run from the beginning", file=sys.stderr)
    carry, start, log_state = trainer.init(np.asarray(seed_keys(config))), 0, None
  own_teachers = teachers.teacher_states(config)  # () without any; a missing one stops the run here
  own_rings = teachers.teacher_rings(config)
  ahead = trainer_lib.compile_ahead(trainer, config, carry, own_teachers, own_rings)
  total, per_chunk = config_lib.num_chunks(config), config_lib.chunk_env_steps(config)
  logger = distributed.NoLogger()
  if jax.process_index() == 0:
    os.makedirs(run_dir, exist_ok=True)
    if record is not None:
      run_folder.write_record(run_dir, record)
    logger = Logger(run_dir, config.seeds, total * per_chunk, state=log_state, start_time=t0)
    _announce(config, trainer, track_json, run_dir, total * per_chunk)
  saved = (
    f"the last good checkpoint ({ckpt_path}, {start * per_chunk} env steps) is kept"
    if start
    else "no checkpoint had been written yet"
  )
  writer = run_folder.CheckpointWriter(ckpt_path)
  try:
    best = run_folder.BestKeeper(run_dir, meta, config.seeds, resume)
    context = LoopContext(
      config=config,
      trainer=trainer,
      logger=logger,
      meta=meta,
      best=best,
      ckpt_path=ckpt_path,
      writer=writer,
      on_chunk=on_chunk,
      ahead=ahead,
      teacher_states=own_teachers,
      teacher_rings=own_rings,
    )
    code = _loop(context, carry, start, saved)
  finally:
    try:
      writer.wait()  # the last checkpoint is on disk when run returns or raises
    finally:
      logger.close()
  if code == 0 and jax.process_index() == 0:
    for line in best.summary():
      print(line, file=sys.stderr, flush=True)
  return code


def _announce(config, trainer: Trainer, track_json: dict, run_dir: str, steps: int) -> None:
  """The first line of a run on stderr: what trains on what, where, and where it goes."""
  mesh = trainer.layout.mesh
  where = f"{mesh.size} device(s)" + (f" of {jax.process_count()} processes" if jax.process_count() > 1 else "")
  if trainer.pipeline is not None:
    where = f"{trainer.pipeline.actor_device} acting and {trainer.pipeline.learner_device} learning (asynchronous)"
  print(
    f"training {config.agent.algo} ({config.agent.dropout} dropout) on {track_json['name']} with "
    f"{','.join(config.sensors)}: {config.seeds} seed(s) x {config.num_envs} envs on {where}, "
    f"{steps} steps -> {run_dir}",
    file=sys.stderr,
    flush=True,
  )


@dataclasses.dataclass(frozen=True)
class LoopContext:
  """What the host loop of a run works with besides the carry (built once by `run`).

  Attributes:
    config: the run's TrainConfig.
    trainer: its jitted pieces (trainer.make_trainer).
    logger: RUN/metrics.csv and the progress line (distributed.NoLogger on processes other than 0).
    meta: the manifest entries of this run's checkpoints (run_folder.checkpoint_meta).
    best: the keeper of RUN/best.npz.
    ckpt_path: RUN/checkpoint.npz.
    writer: what writes it (run_folder.CheckpointWriter, in a background thread).
    on_chunk: hook called with the finished chunk count after each chunk, or None.
    ahead: the thread that compiles the evaluation and the distillation (trainer.compile_ahead), or None.
    teacher_states: the configuration teachers' train states (teachers.teacher_states), () without any.
    teacher_rings: their runs' replay rings (teachers.teacher_rings), () without distill_teacher_rings.
  """

  config: config_lib.TrainConfig
  trainer: Trainer
  logger: object
  meta: dict
  best: run_folder.BestKeeper
  ckpt_path: str
  writer: run_folder.CheckpointWriter
  on_chunk: Callable | None = None
  ahead: threading.Thread | None = None
  teacher_states: tuple = ()
  teacher_rings: tuple = ()

  def compiled(self) -> None:
    """Waits until the evaluation and the distillation compiled ahead are ready."""
    if self.ahead is not None:
      self.ahead.join()


def _loop(context: LoopContext, carry, start: int, saved: str) -> int:
  """The chunks of `run` from chunk `start`: train, check, log, evaluate, checkpoint. `saved` says
  which checkpoint is kept should the first chunk diverge."""
  trainer = context.trainer
  if trainer.pipeline is not None:
    return _loop_async(context, carry, start, saved)
  with _SigintFlag() as sigint:
    host = _HostSteps(context, start, saved, sigint)
    for c in range(start, host.total):
      carry, summary = trainer.chunk(carry, np.int32(c))
      stop = host.after_chunk(c, jax.device_get(summary), lambda: carry.train_state)
      if stop in ("lapped", "patience") or c + 1 == host.total:  # the run's end
        carry = host.finish(carry)
      if host.checkpoint_due(c, stop):
        host.save(c, carry)
      if stop:
        return INTERRUPTED if stop == "interrupted" else 0
  return 0


def _loop_async(context: LoopContext, carry, start: int, saved: str) -> int:
  """`_loop` of an asynchronous run (asynchronous.async_chunk: the actor's and the learner's chunks
  run at the same time). A checkpoint first inserts the chunk's steps, so that it holds a plain
  Carry and a resumed run continues bit for bit."""
  pipe = context.trainer.pipeline
  actor, learner, pending = asynchronous.start_async(pipe, carry)
  with _SigintFlag() as sigint:
    host = _HostSteps(context, start, saved, sigint)
    for c in range(start, host.total):
      actor, learner, pending, env_summary, update_summary = asynchronous.async_chunk(pipe, actor, learner, pending, c)
      summary = {**jax.device_get(env_summary), **jax.device_get(update_summary)}
      stop = host.after_chunk(c, summary, lambda: learner.train_state)
      if host.checkpoint_due(c, stop):
        learner, pending = pipe.insert_chunk(learner, pending), None
        host.save(c, asynchronous.join_parts(actor, learner))
      if stop:
        return INTERRUPTED if stop == "interrupted" else 0
  return 0


class _HostSteps:
  """Host only: what `_loop` does between chunks (checks, logs, evaluations, checkpoints)."""

  def __init__(self, context: LoopContext, start: int, saved: str, sigint: _SigintFlag):
    self.context, self.saved, self.sigint = context, saved, sigint
    self.total, self.per_chunk = config_lib.num_chunks(context.config), config_lib.chunk_env_steps(context.config)
    self.rate_t, self.rate_steps = time.time(), start * self.per_chunk

  def after_chunk(self, c: int, summary: dict, train_state: Callable) -> str | None:
    """Checks, logs and evaluates chunk c (train_state() = the state to evaluate). Returns None to go
    on, or why to stop now: "interrupted" (SIGINT), "lapped" (stop_when_lapped) or "patience"
    (stop_patience)."""
    config, logger = self.context.config, self.context.logger
    before, after, last = c * self.per_chunk, (c + 1) * self.per_chunk, c + 1 == self.total
    self.context.writer.check()  # a checkpoint write that failed stops the run
    _check_finite(summary, before, after, self.saved)
    logger.add_chunk(summary)
    lapped = waited = False
    if config_lib.crossed(config.eval_every, before, after) or (last and config.eval_every > 0):
      state = train_state()
      self.context.compiled()
      result = jax.device_get(self.context.trainer.evaluate(state))
      lapped = bool(np.all(result.pop("eval_lapped") >= 1.0)) and config.stop_when_lapped and not last
      logger.add_eval(result)
      self.context.best.add(result, state, after)
      if config.stop_patience:  # process 0's best.npz decides (the others keep no bests)
        since = self.context.best.evaluations_since_best(after, config.eval_every)
        waited = distributed.any_process(since >= config.stop_patience) and not last and not lapped
    if config_lib.crossed(config.log_every, before, after) or last or lapped:
      logger.write_rows(after)
    now = time.time()
    logger.progress(
      after,
      (after - self.rate_steps) * config.seeds / max(now - self.rate_t, 1e-9),
      summary["episode_return"],
      summary["episode_laps"],
    )
    self.rate_t, self.rate_steps = now, after
    if self.context.on_chunk is not None:
      self.context.on_chunk(c + 1)
    if distributed.any_process(self.sigint.raised):
      return "interrupted"
    if lapped and jax.process_index() == 0:
      print(
        f"\nstopping at {after:,} env steps: every evaluation episode of every seed drove a lap "
        "(stop_when_lapped)"
        + (
          "" if config.keep_best or self.context.trainer.distill is not None else "; the last checkpoint is this policy"
        ),
        file=sys.stderr,
        flush=True,
      )
    if waited and jax.process_index() == 0:
      print(
        f"\nstopping at {after:,} env steps: no seed's evaluation has beaten its best for "
        f"{config.stop_patience} evaluations (stop_patience)",
        file=sys.stderr,
        flush=True,
      )
    return "lapped" if lapped else "patience" if waited else None

  def checkpoint_due(self, c: int, stop: str | None) -> bool:
    """A checkpoint after chunk c: at checkpoint_every, at the end, and before stopping."""
    before, after = c * self.per_chunk, (c + 1) * self.per_chunk
    return (
      config_lib.crossed(self.context.config.checkpoint_every, before, after) or c + 1 == self.total or stop is not None
    )

  def finish(self, carry):
    """The run's end: each seed's best evaluated train state where the run ends with it (the
    distillation's best teacher, config.distill_teacher, or config.keep_best where nothing is
    distilled), then the distillation (trainer.distill) with its progress and the
    per-configuration action errors at its first and last tenth of steps on stderr."""
    config, distill, t = self.context.config, self.context.trainer.distill, time.time()
    self.context.compiled()
    if (config.distill_teacher == "best") if distill is not None else config.keep_best:
      carry = run_folder.with_best_train_state(self.context.trainer, config, carry, self.context.best.path)
    if distill is None:
      if config.keep_best and jax.process_index() == 0:
        print(
          "\nthe last checkpoint holds each seed's best evaluated train state (keep_best)", file=sys.stderr, flush=True
        )
      return carry
    if jax.process_index() == 0:
      print(
        f"\ndistilling the {config.distill_teacher} all-sensor policy into every sub-policy"
        + (f" ({', '.join(config.distill_config_teachers)} of their own)" if config.distill_config_teachers else "")
        + (" on their runs' replay rings" if config.distill_teacher_rings else "")
        + ": "
        f"{config.distill_updates} steps of {config.distill_batch_size} replay states"
        + (
          f" in {config.distill_rounds} rounds, the students driving {config.distill_collect_steps} steps "
          "before each but the first ..."
          if config.distill_rounds > 1
          else " ..."
        ),
        file=sys.stderr,
        flush=True,
      )
    carry, loss = distill(carry, self.context.teacher_states, self.context.teacher_rings)
    loss = np.asarray(jax.device_get(loss))  # (K, U, N)
    if jax.process_index() == 0:
      for line in distill_report(loss, config.sensors, time.time() - t, teachers.describe(config)):
        print(line, file=sys.stderr, flush=True)
    return carry

  def save(self, c: int, carry) -> None:
    """Starts writing the checkpoint of the whole carry after chunk c (the writer's thread)."""
    after, context = (c + 1) * self.per_chunk, self.context
    context.writer.save(carry, dict(context.meta, chunks_done=c + 1, env_steps=after, logger=context.logger.state()))
    self.saved = f"the last good checkpoint ({context.ckpt_path}, {after} env steps) is kept"


def distill_report(loss: np.ndarray, sensors: tuple, seconds: float, own_teachers: dict | None = None) -> list:
  """Lines on a distillation's loss (K, U, N): each configuration's mean squared action error
  over the seeds at the first and the last tenth of its steps; own_teachers maps a configuration
  index to the name of its own teacher, where it has one."""
  names = [sensor_dropout.subset_name(row, sensors) for row in sensor_dropout.dropping_configs(len(sensors))]
  tenth, own_teachers = max(1, loss.shape[1] // 10), own_teachers or {}
  teacher = "its teacher (the all-sensor policy unless named)" if own_teachers else "the all-sensor policy"
  lines = [f"distilled in {seconds:.1f} s; mean squared action error against {teacher}, first -> last tenth:"]
  for j, name in enumerate(names):
    first, last = np.nanmean(loss[:, :tenth, j]), np.nanmean(loss[:, -tenth:, j])
    lines.append(
      f"  {name:<24} {first:.4f} -> {last:.4f}" + (f"  (teacher {own_teachers[j]})" if j in own_teachers else "")
    )
  return lines
