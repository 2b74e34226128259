"""`mjx-racer eval`: its options and the command (host code)."""

from __future__ import annotations

import argparse
import json
import sys

import jax

from mjx_racer.evaluation.policy import WHICH, load_policy
from mjx_racer.evaluation.sweep import FAILURE_MODES, STARTS, evaluate, format_table


SPLITS = {"auto": None, "on": True, "off": False}


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Options of `mjx-racer eval`."""
  parser.add_argument("run", help="run folder written by `mjx-racer train`")
  parser.add_argument("--track", nargs="+", help="tracks to evaluate on (default: the run's track)")
  parser.add_argument("--episodes", type=int, default=10, help="episodes per configuration, noise level and seed")
  parser.add_argument(
    "--noise", nargs="+", default=["0"], help="noise levels: SIGMA (every sensor, in its units) or sensor=SIGMA,..."
  )
  parser.add_argument("--failures", choices=FAILURE_MODES, default="all-subsets")
  parser.add_argument("--seeds", type=int, nargs="+", help="which of the run's seeds (default: all)")
  parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation episodes")
  parser.add_argument("--max-steps", type=int, help="episode length (default: the run's eval_max_steps)")
  parser.add_argument("--start", choices=STARTS, default="random", help="episode start on the centerline")
  parser.add_argument(
    "--checkpoint",
    choices=WHICH,
    default="last",
    help="the run's last checkpoint or each seed's best training evaluation",
  )
  parser.add_argument(
    "--split",
    choices=SPLITS,
    default="auto",
    help="one compiled program per group of episodes that need the same env and noise draws (the "
    "camera-free ones render nothing, the clean ones draw no noise); auto = for sweeps of 200k env "
    "steps or more (docs/performance.md)",
  )
  parser.add_argument("--json", help="write the full result here")


def main(args) -> int:
  """`mjx-racer eval`: prints the table, writes --json; ValueError on bad input."""
  first = load_policy(args.run, 0, args.checkpoint)
  seeds = range(first.config.seeds) if args.seeds is None else args.seeds
  policies = [first if s == 0 else load_policy(args.run, s, args.checkpoint) for s in seeds]
  result = evaluate(
    policies,
    args.track or [None],
    args.episodes,
    args.noise,
    args.failures,
    jax.random.PRNGKey(args.seed),
    args.max_steps,
    args.start,
    split=SPLITS[args.split],
  )
  result = dict(run=args.run, checkpoint=args.checkpoint, key_seed=args.seed, **result)
  print(format_table(result))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
    print(f"wrote {args.json}", file=sys.stderr)
  return 0
