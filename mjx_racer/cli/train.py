"""`mjx-racer train`: its options, how they resolve to a run, and the command (host code)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from mjx_racer.sim.track import load_track
from mjx_racer.training import checkpoint, config as config_lib, distributed, loop, run_folder


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Options of `mjx-racer train` (None = keep the preset's value); checked by TrainConfig.validate."""
  parser.add_argument("--config", default="cpu-default", help=f"preset: {', '.join(config_lib.PRESETS)}")
  parser.add_argument("--algo", help="ddpg or naf")
  parser.add_argument("--sensors", help="comma-separated subset of physical,laser,camera")
  parser.add_argument("--dropout", help="none, standard or sensor")
  parser.add_argument("--dropout-probs", metavar="P,P,...",
                      help="Sensor Dropout probabilities of the 2^M-1 non-empty configurations (or 2^M, empty first)")
  parser.add_argument("--aux-weight", type=float, help="lambda of the auxiliary loss (needs --dropout sensor)")
  parser.add_argument("--fusion", choices=("paper", "balanced"),
                      help="how sensor blocks join the fused state: the paper's rescaling on the blocks as they are, "
                           "or every block normalised to one scale in every dropping configuration (default: paper)")
  parser.add_argument("--sd-objective", choices=("sampled", "all"),
                      help="DDPG: the actor's Sensor Dropout loss on one sampled configuration per sample (the "
                           "paper's), or on every configuration weighted by its probability (default: sampled)")
  parser.add_argument("--critic-dropout", action=argparse.BooleanOptionalAction, default=None,
                      help="drop sensors in the critic (NAF: V and L) too (default: no, it sees every sensor)")
  parser.add_argument("--lr-decay-updates", type=int, metavar="N",
                      help="beyond the paper: every learning rate falls linearly to 0 over N updates (0 = constant)")
  parser.add_argument("--n-step", type=int, help="n of the n-step returns (1 = one-step targets, the paper's)")
  parser.add_argument("--start-speed-max", type=float, metavar="V",
                      help="training resets draw their speed from [start_speed, V] m/s (0 = off: every reset at start_speed)")
  parser.add_argument("--start-history", action=argparse.BooleanOptionalAction, default=None,
                      help="the frame stacks of a moving training reset show the car moving (default: no)")
  parser.add_argument("--brake-prob", type=float, metavar="P",
                      help="probability per env and step that exploration brakes by a uniform amount")
  parser.add_argument("--brake-anneal", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: the brake probability decays with the exploration-noise scale")
  parser.add_argument("--grad-clip", type=float, metavar="G", help="clip each network's gradient to global norm G (0 = off)")
  parser.add_argument("--twin-critic", action=argparse.BooleanOptionalAction, default=None,
                      help="DDPG, beyond the paper: TD3's clipped double Q (two critics, the smaller target)")
  parser.add_argument("--target-noise", type=float, metavar="SIGMA",
                      help="DDPG, beyond the paper: TD3's target policy smoothing noise std (0 = off)")
  parser.add_argument("--simultaneous-updates", action=argparse.BooleanOptionalAction, default=None,
                      help="DDPG, beyond the paper: the actor's gradient from the critic before this update's "
                           "critic step (Baselines' DDPG, brax SAC), computed alongside it (default: after it)")
  parser.add_argument("--target-batch-stats", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: the Bellman target's networks use the next-state batch's "
                           "batch-norm statistics, as the online critic does (default: running statistics)")
  parser.add_argument("--asynchronous", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: act and learn at the same time on two devices (the acting "
                           "policy is one chunk older)")
  parser.add_argument("--eval-episodes", type=int, metavar="E",
                      help="beyond the paper: deterministic episodes per evaluation (the fixed start, then random "
                           "starts); their means pick best.npz (default: the preset's)")
  parser.add_argument("--stop-when-lapped", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: stop at the first evaluation in which every episode of every seed "
                           "laps (cpu-default and cpu-naf do)")
  parser.add_argument("--eval-every", type=int, metavar="N", help="env steps between evaluations (0 = never)")
  parser.add_argument("--track", help="shipped track name or track JSON path")
  parser.add_argument("--steps", type=int, help="env steps per seed, summed over envs")
  parser.add_argument("--num-envs", type=int)
  parser.add_argument("--batch-size", type=int)
  parser.add_argument("--updates-per-step", type=int, help="gradient updates per vectorized env step")
  parser.add_argument("--seeds", type=int, help="K seeds trained together (vmap)")
  parser.add_argument("--seed", type=int, help="base seed S")
  parser.add_argument("--out", help="run folder (default runs/<preset>)")
  parser.add_argument("--resume", metavar="RUN", help="continue RUN from its last checkpoint (--steps may extend it)")
  parser.add_argument("--devices", type=int, metavar="D",
                      help="devices to split envs, replay and minibatch over (default: all; any D resumes any run)")
  parser.add_argument("--coordinator", metavar="HOST:PORT",
                      help="jax.distributed coordinator (process 0's address); or JAX_COORDINATOR_ADDRESS")
  parser.add_argument("--num-processes", type=int, metavar="P", help="processes of a multi-host run; or JAX_NUM_PROCESSES")
  parser.add_argument("--process-id", type=int, metavar="I", help="this process, 0 .. P-1; or JAX_PROCESS_ID")


_OVERRIDES = ("algo", "sensors", "dropout", "dropout_probs", "critic_dropout", "aux_weight", "fusion", "sd_objective", "lr_decay_updates", "n_step",
              "start_speed_max", "start_history",
              "brake_prob", "brake_anneal", "grad_clip", "twin_critic", "simultaneous_updates", "target_noise", "target_batch_stats", "asynchronous", "stop_when_lapped", "eval_episodes", "eval_every", "track", "steps", "num_envs",
              "batch_size", "updates_per_step", "seeds", "seed")


def _probs(text: str | None) -> tuple | None:
  """--dropout-probs as a tuple of floats (None when not given)."""
  if text is None:
    return None
  try:
    return tuple(float(p) for p in text.split(","))
  except ValueError:
    raise ValueError(f"--dropout-probs must be comma-separated numbers, got {text!r}") from None


def resolve_args(args) -> tuple:
  """(config, track JSON dict, run dir, resume, config.json record or None) from parsed CLI args.

  Nothing is written here; loop.run writes the record once the checkpoint is checked too.
  """
  if args.resume:
    extra = [k for k in _OVERRIDES if k != "steps" and getattr(args, k, None) is not None]
    if extra or args.out:
      raise ValueError(f"--resume continues a run as configured; only --steps may change (got --{(extra or ['out'])[0].replace('_', '-')})")
    config, track_json, preset = run_folder.read_run(args.resume)
    record = None
    if args.steps is not None:
      config = dataclasses.replace(config, steps=args.steps).validate()
      record = config_lib.run_record(config, track_json, preset)
    return config, track_json, args.resume, True, record
  overrides = {k: getattr(args, k, None) for k in _OVERRIDES}
  overrides["dropout_probs"] = _probs(overrides["dropout_probs"])
  config = config_lib.resolve(args.config, **overrides)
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
