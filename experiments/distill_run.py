"""Distil a finished run's last checkpoint into a new run folder, as `--distill-updates` would have.

    python -m experiments.distill_run runs/NAME runs/NAME-distilled [--updates 2000] [--batch-size 128] [--lr 3e-4]
        [--teacher last|best] [--rounds R] [--collect-steps S] [--throttle-expectile TAU]
        [--config-teacher SUBSET=TEACHER_RUN[:last|best] ...] [--teacher-rings] [--ring-steps N] [--frozen camera]

Loads RUN/checkpoint.npz (every seed's train state and replay ring; with `--teacher best`, each
seed's train state from RUN/best.npz instead), runs the distillation of `mjx_racer.learn.distill`
on it through the same jitted step as the end of a training run with `--distill-updates UPDATES
--distill-batch-size B --distill-lr LR --distill-teacher T --distill-rounds R
--distill-collect-steps S --distill-throttle-expectile TAU` (keys split from each seed's carry,
so on one machine the result equals that run's), and writes OUT with that configuration
recorded, the distilled checkpoint and the run's best.npz and metrics.csv. So the distillation
of an already trained run can be measured against the run itself:
`mjx-racer eval OUT --checkpoint last --failures all-subsets` beside `mjx-racer eval RUN ...`.

`--config-teacher physical=runs/phys` (`--distill-config-teachers`, beyond the paper) teaches the `physical` sub-policy the
actions of another run's policy instead of the all-sensor one's: a run of the same number of
seeds whose sensors the configuration keeps (seed k teaches seed k; its last checkpoint, or
`:best`). Every other configuration keeps the all-sensor teacher. `--teacher-rings`
(`--distill-teacher-rings`) teaches those configurations on their teacher runs' replay rings, and
`--ring-steps N` (`--distill-ring-steps`) adds N steps on those rings alone after each step.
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
from mjx_racer.training import checkpoint, config as config_lib, loop, run_folder, teachers  # noqa: E402
from mjx_racer.training import trainer as trainer_lib  # noqa: E402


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
  config_teachers: tuple = (),
  teacher_rings: bool = False,
  ring_steps: int = 0,
  frozen: tuple = (),
) -> list:
  """Writes out_dir (see the module docstring); returns the distillation's report lines.
  config_teachers: TrainConfig.distill_config_teachers's 'SUBSET=RUN[:last|best]' entries;
  teacher_rings, ring_steps: TrainConfig.distill_teacher_rings, distill_ring_steps.
  ValueError for a folder that is not a finished run, an existing out_dir or a bad setting."""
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
    distill_config_teachers=tuple(config_teachers),
    distill_teacher_rings=teacher_rings,
    distill_ring_steps=ring_steps,
    distill_frozen=tuple(frozen),
  ).validate()
  trainer = trainer_lib.make_trainer(distilled, json.dumps(track_json, sort_keys=True))
  teacher_states, rings = teachers.teacher_states(distilled), teachers.teacher_rings(distilled)
  carry, _, _ = run_folder.restore(trainer, config, ckpt, run_folder.checkpoint_meta(config, track_json))
  if teacher == "best":
    carry = run_folder.with_best_train_state(trainer, config, carry, os.path.join(run_dir, checkpoint.BEST_FILENAME))
  print(
    f"distilling {run_dir}: {updates} steps of {batch_size} replay states per seed in {rounds} round(s) ...",
    file=sys.stderr,
    flush=True,
  )
  t = time.time()
  carry, loss = trainer.distill(carry, teacher_states, rings)
  loss = np.asarray(jax.device_get(loss))
  lines = loop.distill_report(loss, config.sensors, time.time() - t, teachers.describe(distilled))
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
  parser.add_argument(
    "--teacher-rings",
    action="store_true",
    help="teach those sub-policies on their teacher runs' replay rings (--distill-teacher-rings)",
  )
  parser.add_argument(
    "--ring-steps",
    type=int,
    default=0,
    help="steps on those rings alone after each step, their teachers' sensors only (--distill-ring-steps)",
  )
  parser.add_argument(
    "--frozen",
    default="",
    help="comma-separated sensors whose feature extractors stay as they are, e.g. camera (--distill-frozen)",
  )
  args = parser.parse_args(argv)
  try:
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
      args.config_teacher,
      args.teacher_rings,
      args.ring_steps,
      tuple(s for s in args.frozen.split(",") if s),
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
