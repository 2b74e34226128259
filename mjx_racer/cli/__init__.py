"""The `mjx-racer` command line (host code).

    mjx-racer track show NAME_OR_PATH [--out preview.png]
    mjx-racer bench [--num-envs 64] [--json OUT]
    mjx-racer train ...        (see `mjx-racer train --help`)
    mjx-racer eval RUN [--track T ...] [--episodes N] [--noise SIGMA ...] [--failures MODE] [--json OUT]
    mjx-racer render RUN [--track T] [--sensors S] [--steps N] --out rollout.gif

Bad input (a broken track file, an unknown option) prints one line on stderr and
exits with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import os
import sys


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line, status 2, like every other input error
    print(f"{self.prog}: error: {message}", file=sys.stderr)
    sys.exit(2)


def _track_show(args) -> int:
  from mjx_racer.sim.track import load_track
  from mjx_racer.sim.preview import track_preview

  track = load_track(args.track)
  print(f"track    {track.name}  ({track.source})")
  print(f"length   {track.length:.1f} m")
  print(f"width    {track.width:g} m")
  print(f"min corner radius {track.min_radius:.1f} m")
  if args.out:
    track_preview(track).save(args.out)
    print(f"preview  {args.out}")
  return 0


def _bench(args) -> int:
  from mjx_racer.bench.suite import run_bench

  return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
  parser = _Parser(prog="mjx-racer", description=__doc__.split("\n\n")[0])
  sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
  track = sub.add_parser("track", help="inspect tracks").add_subparsers(
    dest="track_command", required=True, parser_class=_Parser
  )
  show = track.add_parser("show", help="print length, width, minimum corner radius; draw a preview PNG")
  show.add_argument("track", help="shipped track name or path to a track JSON file")
  show.add_argument("--out", help="write a top-down PNG preview here")
  show.set_defaults(func=_track_show)
  bench = sub.add_parser("bench", help="measure simulator and training throughput")
  from mjx_racer.bench.suite import add_arguments as bench_args

  bench_args(bench)
  bench.set_defaults(func=_bench)
  from mjx_racer.cli import evaluate, render, train

  train_parser = sub.add_parser("train", help="train a DDPG or NAF policy")
  train.add_arguments(train_parser)
  train_parser.set_defaults(func=train.main)
  evaluate_parser = sub.add_parser("eval", help="evaluate a trained policy over sensor subsets, noise and tracks")
  evaluate.add_arguments(evaluate_parser)
  evaluate_parser.set_defaults(func=evaluate.main)
  render_parser = sub.add_parser("render", help="video of a deterministic episode beside the policy's inputs")
  render.add_arguments(render_parser)
  render_parser.set_defaults(func=render.main)
  return parser


def _one_device_per_core() -> None:
  """On a CPU, XLA runs one jitted program on one core; one host device per core lets the bench shard."""
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_force_host_platform_device_count" not in flags:  # read when the backend starts
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def _asynchronous_training(args) -> bool:
  """Parsed `train` args that run asynchronously (--asynchronous, an asynchronous preset, or --resume of
  an asynchronous run): it needs a second device, which on a CPU must exist before JAX starts."""
  if args.command != "train" or args.asynchronous is False:
    return False
  if args.asynchronous:
    return True
  from mjx_racer.training import presets, run_folder  # importing starts no JAX backend

  if args.resume:
    try:
      return run_folder.read_record(args.resume).get("asynchronous") is True
    except (OSError, ValueError, AttributeError):
      return False  # `train` says what is wrong with the folder
  preset = presets.PRESETS.get(args.config)
  return bool(preset is not None and preset.asynchronous)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  args = build_parser().parse_args(argv)
  if args.command == "bench" or _asynchronous_training(args):
    _one_device_per_core()
  try:
    return int(args.func(args) or 0)
  except ValueError as e:  # TrackError, EnvConfigError, config errors: one line, status 2
    print(f"mjx-racer: error: {e}", file=sys.stderr)
    return 2
  except OSError as e:  # an unwritable output path, a full disk
    print(f"mjx-racer: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
    return 2
