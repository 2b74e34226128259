"""`mjx-racer render`: its options and the command (host code)."""

from __future__ import annotations

import argparse
import sys

from mjx_racer.evaluation.policy import WHICH, load_policy
from mjx_racer.evaluation.render import check_video_path, rollout_frames, write_video


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Options of `mjx-racer render`."""
  parser.add_argument("run", help="run folder written by `mjx-racer train`")
  parser.add_argument("--track", help="track to drive (default: the run's track)")
  parser.add_argument("--sensors", help="comma-separated working sensors (default: all of the policy's)")
  parser.add_argument("--seed", type=int, default=0, help="which of the run's seeds drives")
  parser.add_argument(
    "--checkpoint",
    choices=WHICH,
    default="last",
    help="the run's last checkpoint or the seed's best training evaluation",
  )
  parser.add_argument("--steps", type=int, default=300, help="at most this many control steps")
  parser.add_argument("--out", required=True, help="video file: .gif, or .mp4 with imageio-ffmpeg")


def main(args) -> int:
  """`mjx-racer render`: writes --out; ValueError on bad input."""
  check_video_path(args.out)  # before the slow part
  policy = load_policy(args.run, args.seed, args.checkpoint)
  frames, dt = rollout_frames(policy, args.track, args.sensors, args.steps)
  write_video(frames, args.out, 1.0 / dt)
  print(f"wrote {args.out}: {len(frames)} frames at {1.0 / dt:g} frames/s (real time)", file=sys.stderr)
  return 0
