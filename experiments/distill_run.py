"""Distil a finished run's last checkpoint into a new run folder, as `--distill-updates` would have.

    python -m experiments.distill_run runs/NAME runs/NAME-distilled [--updates 2000] [--batch-size 128] [--lr 3e-4]
        [--teacher last|best] [--rounds R] [--collect-steps S] [--throttle-expectile TAU]
        [--config-teacher SUBSET=TEACHER_RUN[:last|best] ...]

Loads RUN/checkpoint.npz (every seed's train state and replay ring; with `--teacher best`, each
seed's train state from RUN/best.npz instead), runs the distillation of `mjx_racer.learn.distill`
on it through the same jitted step as the end of a training run with `--distill-updates UPDATES
--distill-batch-size B --distill-lr LR --distill-teacher T --distill-rounds R
--distill-collect-steps S --distill-throttle-expectile TAU` (keys split from each seed's carry,
so on one machine the result equals that run's), and writes OUT with that configuration
recorded, the distilled checkpoint and the run's best.npz and metrics.csv. So the distillation
of an already trained run can be measured against the run itself:
`mjx-racer eval OUT --checkpoint last --failures all-subsets` beside `mjx-racer eval RUN ...`.

`--config-teacher physical=runs/phys` (beyond the paper) teaches the `physical` sub-policy the
actions of another run's policy instead of the all-sensor one's: a run of the same number of
seeds whose sensors the configuration keeps (seed k teaches seed k; its last checkpoint, or
`:best`). Every other configuration keeps the all-sensor teacher.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time

import jax
import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from mjx_racer.evaluation.policy import load_policy  # noqa: E402
from mjx_racer.learn import agents, sensor_dropout  # noqa: E402
from mjx_racer.sim import spec  # noqa: E402
from mjx_racer.training import checkpoint, config as config_lib, loop, run_folder, step  # noqa: E402
from mjx_racer.training import trainer as trainer_lib  # noqa: E402
from mjx_racer.training.sharding import over_seeds  # noqa: E402


def parse_config_teacher(text: str) -> tuple:
  """'SUBSET=RUN[:last|best]' -> (sensors tuple, RUN, which); ValueError for another form."""
  subset, sep, source = text.partition("=")
  run, _, which = source.rpartition(":") if source.endswith((":last", ":best")) else (source, "", "last")
  if not sep or not subset or not run:
    raise ValueError(f"a configuration teacher is SUBSET=RUN[:last|best], e.g. physical=runs/phys, got {text!r}")
  try:
    sensors = spec.canonical_sensors(subset.split("+"))
  except spec.EnvConfigError as e:
    raise ValueError(f"configuration teacher {text!r}: {e}") from None
  return sensors, run, which


def load_config_teachers(config: config_lib.TrainConfig, specs) -> tuple:
  """(teachers, teacher_states) for distill.make_distill from parse_config_teacher's triples:
  each configuration's index and the teacher run's agent, and its seeds' train states stacked on
  a leading seed axis. ValueError for a subset the run does not drop to, a teacher run of another
  seed count, or one that reads a sensor the subset lacks."""
  configs, teachers, states = sensor_dropout.dropping_configs(len(config.sensors)), [], []
  for sensors, run, which in specs:
    mask = [s in sensors for s in config.sensors]
    rows = [j for j, row in enumerate(configs) if list(row) == mask]
    if not set(sensors) <= set(config.sensors) or not rows:
      raise ValueError(f"{'+'.join(sensors)} is not a configuration of the run's sensors {'+'.join(config.sensors)}")
    teacher_config, _, _ = run_folder.read_run(run)
    if teacher_config.seeds != config.seeds:
      raise ValueError(
        f"{run}: a teacher run needs the run's seed count ({config.seeds}), it has {teacher_config.seeds}"
      )
    if not set(teacher_config.sensors) <= set(sensors):
      raise ValueError(
        f"{run} reads {'+'.join(teacher_config.sensors)}, which the configuration {'+'.join(sensors)} does not keep"
      )
    teachers.append((rows[0], agents.make_agent(teacher_config.agent, teacher_config.sensors)))
    seeds = [load_policy(run, seed=k, which=which).train_state for k in range(config.seeds)]
    states.append(jax.tree_util.tree_map(lambda *x: np.stack(x), *seeds))
  return tuple(teachers), tuple(states)


def distill_run(
  run_dir: str,
  out_dir: str,
  updates: int,
  batch_size: int,
  lr: float,
  teacher: str = "last",
  rounds: int = 1,
  collect_steps: int = 1000,
  throttle_expectile: float = 0.5,
  config_teachers=(),
) -> list:
  """Writes out_dir (see the module docstring); returns the distillation's report lines.
  config_teachers: parse_config_teacher's triples. ValueError for a folder that is not a finished
  run, an existing out_dir or a bad setting."""
  config, track_json, preset = run_folder.read_run(run_dir)
  ckpt = os.path.join(run_dir, checkpoint.FILENAME)
  if not os.path.isfile(ckpt):
    raise ValueError(f"{run_dir}: no {checkpoint.FILENAME} (the run has not checkpointed yet)")
  if os.path.exists(out_dir):
    raise ValueError(f"{out_dir} exists; give a new folder")
  distilled = dataclasses.replace(
    config,
    distill_updates=updates,
    distill_batch_size=batch_size,
    distill_lr=lr,
    distill_teacher=teacher,
    distill_rounds=rounds,
    distill_collect_steps=collect_steps,
    distill_throttle_expectile=throttle_expectile,
  ).validate()
  trainer = trainer_lib.make_trainer(distilled, json.dumps(track_json, sort_keys=True))
  teachers, teacher_states = load_config_teachers(config, config_teachers)
  carry, _, _ = run_folder.restore(trainer, config, ckpt, run_folder.checkpoint_meta(config, track_json))
  if teacher == "best":
    carry = run_folder.with_best_train_state(trainer, config, carry, os.path.join(run_dir, checkpoint.BEST_FILENAME))
  print(
    f"distilling {run_dir}: {updates} steps of {batch_size} replay states per seed in {rounds} round(s) ...",
    file=sys.stderr,
    flush=True,
  )
  t = time.time()
  if teachers:
    collect = step.make_collect(distilled, trainer.agent, trainer.env, trainer.layout, distilled.distill_collect_steps)
    fn = trainer_lib.distill_carry(distilled, trainer.agent, collect, teachers)
    carry, loss = jax.jit(over_seeds(fn, config.seeds, mapped_args=1))(carry, teacher_states)
  else:
    carry, loss = trainer.distill(carry)
  loss = np.asarray(jax.device_get(loss))
  named = {index: run for (index, _), (_, run, _) in zip(teachers, config_teachers)}
  lines = loop.distill_report(loss, config.sensors, time.time() - t, named)
  os.makedirs(out_dir)
  run_folder.write_record(out_dir, config_lib.run_record(distilled, track_json, preset))
  for name in (checkpoint.BEST_FILENAME, "metrics.csv"):
    if os.path.isfile(os.path.join(run_dir, name)):
      shutil.copy(os.path.join(run_dir, name), out_dir)
  saved = checkpoint.read_manifest(ckpt)["meta"]
  meta = dict(
    run_folder.checkpoint_meta(distilled, track_json),
    **{k: saved[k] for k in ("chunks_done", "env_steps", "logger") if k in saved},
  )
  run_folder.save_checkpoint(os.path.join(out_dir, checkpoint.FILENAME), carry, meta)
  return lines


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("run", help="run folder written by `mjx-racer train`")
  parser.add_argument("out", help="new folder for the distilled run")
  parser.add_argument("--updates", type=int, default=2000, help="distillation steps (--distill-updates)")
  parser.add_argument("--batch-size", type=int, default=128, help="replay states per step (--distill-batch-size)")
  parser.add_argument("--lr", type=float, default=3e-4, help="Adam's rate (--distill-lr)")
  parser.add_argument(
    "--teacher", choices=config_lib.DISTILL_TEACHERS, default="last", help="which policy teaches (--distill-teacher)"
  )
  parser.add_argument("--rounds", type=int, default=1, help="rounds (--distill-rounds)")
  parser.add_argument(
    "--collect-steps", type=int, default=1000, help="steps the students drive before a round (--distill-collect-steps)"
  )
  parser.add_argument(
    "--throttle-expectile",
    type=float,
    default=0.5,
    help="the accelerator's expectile (--distill-throttle-expectile; 0.5 = the squared error)",
  )
  parser.add_argument(
    "--config-teacher",
    action="append",
    default=[],
    metavar="SUBSET=RUN[:last|best]",
    help="a sub-policy's own teacher: another run's policy of those sensors (repeatable)",
  )
  args = parser.parse_args(argv)
  try:
    config_teachers = [parse_config_teacher(t) for t in args.config_teacher]
    lines = distill_run(
      args.run,
      args.out,
      args.updates,
      args.batch_size,
      args.lr,
      args.teacher,
      args.rounds,
      args.collect_steps,
      args.throttle_expectile,
      config_teachers,
    )
  except ValueError as e:
    print(f"distill_run: error: {e}", file=sys.stderr)
    return 2
  for line in lines:
    print(line)
  print(f"wrote {args.out}; evaluate it with `mjx-racer eval {args.out} --checkpoint last --failures all-subsets`")
  return 0


if __name__ == "__main__":
  sys.exit(main())
