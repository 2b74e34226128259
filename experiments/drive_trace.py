"""Where and how a trained policy drives: one deterministic episode from the track's start.

    python -m experiments.drive_trace runs/default [--checkpoint best] [--steps 2500] [--rows 40]
        [--sensors physical,laser] [--track testing]

Prints the episode's end (steps, meters, why), how many steps braked (accel < 0), the speed
range, and a trace of forward speed, lateral position, heading, steering and accel (host code).
The same episode as the training evaluation, but compiled as its own program: float rounding
differs, so a policy at the edge of grip may end elsewhere.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from mjx_racer.evaluation.policy import WHICH, load_policy  # noqa: E402
from mjx_racer.sim.track import load_track  # noqa: E402
from mjx_racer.training import config as config_lib  # noqa: E402


def trace(policy, steps: int, working=None, track=None) -> dict:
  """Per-step arrays of one episode (fixed start, speed 0), cut where it ended: the sub-policy of the
  `working` sensors (None = all) on `track` (a Track; None = the run's)."""
  options = config_lib.eval_env_options(policy.config, max_steps=steps + 1)  # done = a real ending
  env = policy.make_env(track=track, **options)
  full = jnp.asarray([s in (working or policy.sensors) for s in policy.sensors])

  def drive_step(state, _):
    action = policy.act(state.obs, full)
    nxt = env.step(state, action)
    return nxt, dict(
      physical=state.obs["physical"],
      action=action,
      progress=nxt.metrics["progress"],
      laps=nxt.metrics["laps"],
      done=nxt.done,
    )

  _, out = jax.jit(lambda key: jax.lax.scan(drive_step, env.reset(key), None, length=steps))(jax.random.PRNGKey(0))
  out = jax.device_get(out)
  end = int(np.argmax(out["done"])) + 1 if np.any(out["done"]) else steps
  return {k: np.asarray(v)[:end] for k, v in out.items()}


def summary(t: dict) -> str:
  n, accel, vx = len(t["done"]), t["action"][:, 1], t["physical"][:, 0]
  why = "the episode ended (off track, backwards, stalled or non-finite)" if t["done"][-1] else "reached the step limit"
  return (
    f"{n} steps, {t['progress'][-1]:.0f} m, {int(t['laps'][-1])} laps; {why}\n"
    f"braking steps (accel < 0): {int(np.sum(accel < 0))} of {n}; forward speed "
    f"{vx.min():.1f}-{vx.max():.1f} m/s, mean accel {accel.mean():.2f}"
  )


def table(t: dict, rows: int) -> str:
  lines = ["step  progress_m   vx_m/s  trackPos  heading   steer   accel"]
  for i in sorted(set(np.linspace(0, len(t["done"]) - 1, min(rows, len(t["done"]))).astype(int))):
    p, a = t["physical"][i], t["action"][i]
    lines.append(f"{i:4d} {t['progress'][i]:10.1f} {p[0]:8.2f} {p[3]:9.2f} {p[4]:8.2f} {a[0]:7.2f} {a[1]:7.2f}")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("run", help="run folder written by `mjx-racer train`")
  parser.add_argument("--checkpoint", choices=WHICH, default="last")
  parser.add_argument("--seed", type=int, default=0, help="which of the run's seeds drives")
  parser.add_argument("--steps", type=int, default=2500, help="episode limit in control steps")
  parser.add_argument("--rows", type=int, default=40, help="rows of the printed trace")
  parser.add_argument("--sensors", help="the working sensors, comma-separated (default: all of the run's)")
  parser.add_argument("--track", help="a track name or JSON file (default: the run's)")
  args = parser.parse_args(argv)
  policy = load_policy(args.run, args.seed, args.checkpoint)
  working = None
  if args.sensors:
    working = tuple(args.sensors.split(","))
    if not set(working) <= set(policy.sensors):
      parser.error(f"--sensors must be a subset of the run's sensors {','.join(policy.sensors)}, got {args.sensors}")
  t = trace(policy, args.steps, working, None if args.track is None else load_track(args.track))
  print(summary(t))
  print(table(t, args.rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
