"""`mjx-racer train`: its options, how they resolve to a run, and the command (host code)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from mjx_racer.cli import options
from mjx_racer.learn import sensor_dropout
from mjx_racer.learn.agents import AgentConfig
from mjx_racer.learn.agents.common import SD_OBJECTIVES
from mjx_racer.sim import spec
from mjx_racer.sim.track import load_track
from mjx_racer.training import checkpoint, config as config_lib, distributed, loop, presets, run_folder


def _probs(text: str | None) -> tuple | None:
  """--dropout-probs as a tuple of floats (None when not given)."""
  if text is None:
    return None
  try:
    return tuple(float(p) for p in text.split(","))
  except ValueError:
    raise ValueError(f"--dropout-probs must be comma-separated numbers, got {text!r}") from None


TRAIN_OPTIONS = tuple(f.name for f in dataclasses.fields(config_lib.TrainConfig) if f.name != "agent")
"""TrainConfig fields with a flag: all but the nested agent (whose fields have their own)."""
AGENT_OPTIONS = tuple(f.name for f in dataclasses.fields(AgentConfig))
"""AgentConfig fields with a flag: all of them."""
OPTIONS = TRAIN_OPTIONS + AGENT_OPTIONS
"""Every config field that `mjx-racer train --field-name` overrides (None = the preset's value)."""
_FLAG_EXTRA = {
  "sensors": dict(type=str, metavar="SENSORS", help="comma-separated subset of physical,laser,camera"),
  "dropout_probs": dict(
    type=str,
    metavar="P,P,...",
    help="Sensor Dropout probabilities of the 2^M-1 non-empty configurations (or 2^M, empty first)",
  ),
  "critic_sensors": dict(type=str, metavar="SENSORS", help="the critic's sensors, e.g. physical,laser"),
  "distill_config_teachers": dict(
    type=str,
    metavar="SUBSET=RUN[:best],...",
    help="sub-policies with a teacher of their own: another run's policy of those sensors, e.g. physical=runs/physical",
  ),
  "distill_frozen": dict(
    type=str,
    metavar="SENSORS",
    help="sensors whose feature extractors the distillation leaves as they are, e.g. camera",
  ),
  "fusion": dict(choices=sensor_dropout.FUSIONS),
  "sd_objective": dict(choices=SD_OBJECTIVES),
  "lr_decay_updates": dict(metavar="N"),
  "start_speed_max": dict(metavar="V"),
  "brake_prob": dict(metavar="P"),
  "grad_clip": dict(metavar="G"),
  "target_noise": dict(metavar="SIGMA"),
  "eval_episodes": dict(metavar="E"),
  "eval_every": dict(metavar="N"),
}
"""Flags not inferred from the field's type alone: text parsed by resolve_args, choices, metavars."""
_PARSE = {
  "dropout_probs": _probs,
  "critic_sensors": lambda text: None if text is None else spec.canonical_sensors(text),
  "distill_config_teachers": lambda text: None if text is None else tuple(t for t in text.split(",") if t),
  "distill_frozen": lambda text: None if text is None else tuple(t.strip() for t in text.split(",") if t.strip()),
}
"""Fields whose flag's text resolve_args parses (sensors: presets.resolve splits the comma list)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Options of `mjx-racer train`: one per config field (None = keep the preset's value; checked by
  TrainConfig.validate), then those of the run itself."""
  parser.add_argument("--config", default="cpu-default", help=f"preset: {', '.join(presets.PRESETS)}")
  train = parser.add_argument_group("training (TrainConfig)")
  options.add_field_options(train, config_lib.TrainConfig, TRAIN_OPTIONS, _FLAG_EXTRA)
  agent = parser.add_argument_group("agent (AgentConfig)")
  options.add_field_options(agent, AgentConfig, AGENT_OPTIONS, _FLAG_EXTRA)
  parser.add_argument("--out", help="run folder (default runs/<preset>)")
  parser.add_argument("--resume", metavar="RUN", help="continue RUN from its last checkpoint (--steps may extend it)")
  parser.add_argument(
    "--devices",
    type=int,
    metavar="D",
    help="devices to split envs, replay and minibatch over (default: all; any D resumes any run)",
  )
  parser.add_argument(
    "--coordinator",
    metavar="HOST:PORT",
    help="jax.distributed coordinator (process 0's address); or JAX_COORDINATOR_ADDRESS",
  )
  parser.add_argument(
    "--num-processes", type=int, metavar="P", help="processes of a multi-host run; or JAX_NUM_PROCESSES"
  )
  parser.add_argument("--process-id", type=int, metavar="I", help="this process, 0 .. P-1; or JAX_PROCESS_ID")


def resolve_args(args) -> tuple:
  """(config, track JSON dict, run dir, resume, config.json record or None) from parsed CLI args.

  Nothing is written here; loop.run writes the record once the checkpoint is checked too.
  """
  if args.resume:
    extra = [k for k in OPTIONS if k != "steps" and getattr(args, k, None) is not None]
    if extra or args.out:
      raise ValueError(
        f"--resume continues a run as configured; only --steps may change (got --{(extra or ['out'])[0].replace('_', '-')})"
      )
    config, track_json, preset = run_folder.read_run(args.resume)
    record = None
    if args.steps is not None:
      config = dataclasses.replace(config, steps=args.steps).validate()
      record = config_lib.run_record(config, track_json, preset)
    return config, track_json, args.resume, True, record
  overrides = {k: _PARSE.get(k, lambda v: v)(getattr(args, k, None)) for k in OPTIONS}
  config = presets.resolve(args.config, **overrides)
  track_json = load_track(config.track).to_json()
  run_dir = args.out or os.path.join("runs", args.config)
  if os.path.exists(os.path.join(run_dir, checkpoint.FILENAME)):
    raise ValueError(f"--out {run_dir} already holds a run; use --resume {run_dir} or another --out")
  return config, track_json, run_dir, False, config_lib.run_record(config, track_json, args.config)


def main(args) -> int:
  """`mjx-racer train`: 0 when done, 130 after Ctrl-C (checkpoint written), 3 when training diverged
  (one line on stderr, the last checkpoint kept); ValueError on bad input, OSError on an unwritable run."""
  config, track_json, run_dir, resume, record = resolve_args(args)
  distributed.init_distributed(args.coordinator, args.num_processes, args.process_id)
  try:
    return loop.run(config, track_json, run_dir, resume, record=record, devices=args.devices)
  except loop.TrainingDiverged as e:
    print(f"mjx-racer: error: {e}", file=sys.stderr)
    return loop.DIVERGED
