"""Which driving the training objective prefers: discounted returns of a run's checkpoints.

    python -m experiments.discounted_returns runs/NAME [--checkpoint last best] [--gammas 0.97 0.99 0.995 0.999]
        [--episodes 64] [--steps 1000] [--seed 0]

Each seed's policy (all its sensors) drives `--episodes` episodes from the run's own training
starts (its track, random starts and start speeds, `max_steps=--steps`), and the script prints
per seed and checkpoint the mean discounted return sum_t gamma^t r_t at each gamma, beside the
fraction of episodes that ended early (off the track, backwards, stalled), the mean forward speed
and the mean distance driven. A learner maximises the return at its own gamma; where a policy that
laps scores lower there than one that speeds off the track at the first corner, a run that turns
from the first into the second is following its objective, not failing to learn it.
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
from mjx_racer.evaluation.rollout import make_rollout, run  # noqa: E402
from mjx_racer.learn import agents  # noqa: E402
from mjx_racer.training import run_folder  # noqa: E402

GAMMAS = (0.97, 0.99, 0.995, 0.999)


def discounted(rewards: np.ndarray, gamma: float) -> np.ndarray:
  """sum_t gamma^t rewards[..., t] over the last axis (rewards after an episode's end are 0)."""
  return rewards @ (gamma ** np.arange(rewards.shape[-1]))


def make_episodes(policy, steps: int):
  """A jitted (train_state, keys (E, 2)) -> per-episode arrays, for every seed and checkpoint of
  `policy`'s run (one compile): rewards (E, steps), zero after done; the undiscounted return `ret`,
  `steps` until done, whether it `ended` early (a termination, not the step limit), mean speed and
  distance."""
  env = policy.make_env(max_steps=steps)
  agent = agents.make_agent(policy.config.agent, policy.sensors)
  full = jnp.ones(len(policy.sensors), bool)
  record = lambda _, episode, nxt: dict(
    reward=jnp.where(episode.alive, nxt.reward, 0.0),
    ended=episode.alive & (nxt.info["termination"] > 0),
    speed=jnp.where(episode.alive, nxt.metrics["speed"], 0.0),
  )
  rollout = make_rollout(env, act=lambda train_state, state: agent.act(train_state, state.obs, full), record=record)

  def drive(train_state, key):
    episode, out = run(rollout.step, train_state, rollout.start(env.reset(key)), length=steps)
    speed = jnp.sum(out["speed"]) / jnp.maximum(episode.steps, 1)
    return dict(
      reward=out["reward"],
      ret=episode.ret,
      steps=episode.steps,
      ended=jnp.any(out["ended"]),
      speed=speed,
      distance=episode.last["progress"],
    )

  batched = jax.jit(jax.vmap(drive, in_axes=(None, 0)))
  return lambda train_state, keys: {k: np.asarray(v) for k, v in jax.device_get(batched(train_state, keys)).items()}


def start_keys(episodes: int, seed: int = 0) -> jax.Array:
  """The episodes' keys: the same starts for every policy."""
  return jax.random.split(jax.random.PRNGKey(seed), episodes)


def summary(out: dict, gammas) -> dict:
  """Means over the episodes: {'gamma=G': return, 'ended', 'speed', 'distance'}."""
  row = {f"gamma={g}": float(discounted(out["reward"], g).mean()) for g in gammas}
  row.update(ended=float(out["ended"].mean()), speed=float(out["speed"].mean()), distance=float(out["distance"].mean()))
  return row


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("run", help="run folder written by `mjx-racer train`")
  parser.add_argument("--checkpoint", nargs="+", choices=WHICH, default=list(WHICH))
  parser.add_argument("--gammas", nargs="+", type=float, default=list(GAMMAS))
  parser.add_argument("--episodes", type=int, default=64, help="episodes per seed and checkpoint")
  parser.add_argument("--steps", type=int, default=1000, help="episode limit in control steps")
  parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the starts (the same for every policy)")
  args = parser.parse_args(argv)
  if not all(0 < g < 1 for g in args.gammas):
    parser.error(f"--gammas must lie in (0, 1), got {args.gammas}")
  if args.episodes < 1 or args.steps < 1:
    parser.error("--episodes and --steps must be >= 1")
  try:
    seeds = run_folder.read_run(args.run)[0].seeds
    policies = [(load_policy(args.run, seed, which), which) for seed in range(seeds) for which in args.checkpoint]
  except (OSError, ValueError) as e:  # no such run, a damaged or missing checkpoint
    parser.error(str(e))
  drive, keys = None, start_keys(args.episodes, args.seed)
  header = "".join(f"{'g=' + str(g):>9}" for g in args.gammas)
  print(f"seed checkpoint {header}   ended  speed_m/s  distance_m")
  for policy, which in policies:
    drive = drive or make_episodes(policy, args.steps)
    row = summary(drive(policy.train_state, keys), args.gammas)
    values = "".join(f"{row[f'gamma={g}']:9.0f}" for g in args.gammas)
    print(
      f"{policy.seed:4d} {which:10s} {values}   {row['ended']:5.2f}  {row['speed']:9.1f}  {row['distance']:10.0f}",
      flush=True,
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
