"""Stable-Baselines3 and sbx on the racing env (mjx_racer.sb3): throughput and what they learn.

    python -m experiments.sb3_baseline --algo sac --sensors physical,laser --steps 3000
    python -m experiments.sb3_baseline --algo ppo --num-envs 16 --steps 20000 --json sb3.json
    python -m experiments.sb3_baseline --env-like cpu-default --steps 20000 --eval-episodes 8 --seed 1

Trains one model with the library's defaults (MultiInputPolicy, CPU) on `make_vec_env(track,
sensors, num_envs, max_steps=...)` under VecMonitor, then prints the env steps per second, the
share of the wall time spent stepping the env (both after the env's programs are compiled; the
library's own start-up, sbx's compilation included, counts), and the episodes' returns, laps and lengths
(the last 10). `--env-like PRESET` trains in the env of `mjx-racer train --config PRESET` (its episode
length and random, moving starts); `--eval-episodes E` then drives the model from the E held-out
standing starts of `mjx-racer eval RUN --episodes E` on each `--eval-tracks` circuit
(mjx_racer.sb3.evaluate_model), so that its laps compare with a run's. It needs the sb3 extra
(`make test-sb3` builds such a venv).
"""

import argparse
import json
import time

import numpy as np

ALGOS = ("ppo", "sac", "sbx-sac")


def build(algo: str, env, seed: int):
  """The model of `algo` with the library's defaults, on the CPU."""
  if algo == "sbx-sac":
    import sbx

    return sbx.SAC("MultiInputPolicy", env, seed=seed)
  import stable_baselines3 as sb3_lib

  model = {"ppo": sb3_lib.PPO, "sac": sb3_lib.SAC}[algo]
  return model("MultiInputPolicy", env, seed=seed, device="cpu")


def make_timed(venv):
  """venv under a VecEnvWrapper that adds up the seconds spent in step_wait."""
  from stable_baselines3.common.vec_env import VecEnvWrapper

  class Timed(VecEnvWrapper):
    seconds = 0.0

    def reset(self):
      return self.venv.reset()

    def step_wait(self):
      t0 = time.perf_counter()
      out = self.venv.step_wait()
      Timed.seconds += time.perf_counter() - t0
      return out

  return Timed(venv), Timed


def run(args) -> dict:
  from stable_baselines3.common.vec_env import VecMonitor

  from mjx_racer import sb3

  sensors = tuple(args.sensors.split(","))
  options = env_options(args.env_like, sensors, args.max_steps)
  venv = sb3.make_vec_env(args.track, sensors, args.num_envs, **options)
  venv.reset()  # compile the env's reset and step first: the timings below are of running them
  venv.step_async(np.zeros((args.num_envs, 2), np.float32))
  venv.step_wait()
  timed, clock = make_timed(venv)
  env = VecMonitor(timed, info_keywords=("laps", "progress"))
  model = build(args.algo, env, args.seed)
  print(f"{args.algo} on {args.track} with {','.join(sensors)}: {args.num_envs} car(s), {args.steps} env steps")
  t0 = time.perf_counter()
  model.learn(args.steps, progress_bar=False, log_interval=None if args.algo == "ppo" else 10)
  wall = time.perf_counter() - t0
  episodes = list(model.ep_info_buffer)[-10:]
  result = dict(
    algo=args.algo,
    track=args.track,
    sensors=list(sensors),
    num_envs=args.num_envs,
    steps=int(model.num_timesteps),
    wall_s=round(wall, 1),
    steps_per_s=round(model.num_timesteps / wall, 1),
    env_share=round(clock.seconds / wall, 3),
    last_episodes=len(episodes),
    mean_return=float(np.mean([e["r"] for e in episodes])) if episodes else None,
    mean_laps=float(np.mean([e["laps"] for e in episodes])) if episodes else None,
    mean_length=float(np.mean([e["l"] for e in episodes])) if episodes else None,
    env_options=options,
  )
  if args.eval_episodes:
    result["heldout"] = heldout(model, sensors, args.eval_tracks, args.eval_episodes, options)
  print(json.dumps(result, indent=1))
  if args.save:
    model.save(args.save)
  return result


def env_options(preset, sensors, max_steps: int) -> dict:
  """EnvConfig fields of the training env: `mjx-racer train --config PRESET`'s, or max_steps alone."""
  if preset is None:
    return dict(max_steps=max_steps)
  from mjx_racer.training import config as config_lib, presets

  return config_lib.env_options(presets.resolve(preset, sensors=sensors))


def heldout(model, sensors, tracks, episodes: int, options: dict) -> dict:
  """Per track: laps and progress of each held-out start (mjx-racer eval's, seed 0), all sensors."""
  from mjx_racer import sb3

  result = sb3.evaluate_model(model, sensors, tracks, episodes=episodes, env_options=options)
  out = {}
  for track, by_noise in result["tracks"].items():
    raw = by_noise["0"]["+".join(result["sensors"])]["raw"]
    laps, progress = raw["laps"][0], raw["progress"][0]
    out[track] = dict(lapping_starts=sum(x >= 1 for x in laps), laps=laps, progress=[round(p, 1) for p in progress])
    print(f"{track}: {out[track]['lapping_starts']} of {episodes} held-out starts lap; laps {laps}")
  return out


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--algo", choices=ALGOS, default="sac")
  parser.add_argument("--track", default="training")
  parser.add_argument("--sensors", default="physical,laser", help="comma-separated (sbx: physical and/or laser)")
  parser.add_argument("--num-envs", type=int, default=1)
  parser.add_argument("--steps", type=int, default=3000, help="env steps in all cars together")
  parser.add_argument("--max-steps", type=int, default=1000, help="control steps of an episode")
  parser.add_argument("--env-like", metavar="PRESET", help="train in the env of mjx-racer train --config PRESET")
  parser.add_argument("--eval-episodes", type=int, default=0, help="held-out starts to drive after training")
  parser.add_argument("--eval-tracks", nargs="+", default=["training", "testing"])
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--json", help="also write the result here")
  parser.add_argument("--save", help="save the model here (the library's zip)")
  args = parser.parse_args(argv)
  if args.steps < 1:
    parser.error(f"--steps must be >= 1, got {args.steps}")
  if args.eval_episodes < 0:
    parser.error(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
  result = run(args)
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
