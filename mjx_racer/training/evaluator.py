"""Evaluation during training: deterministic episodes of the current policy, all sensors on."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mjx_racer.evaluation.rollout import make_rollout, run_until_done
from mjx_racer.learn.agents import TrainState


def episode_means(out: dict) -> dict:
  """The eval_* metrics of several episodes ({name: (E,)}): their means, except eval_lap_time, the
  mean over the episodes that lapped (0 when none did)."""
  result = {k: jnp.mean(v) for k, v in out.items()}
  lapped = jnp.sum(out["eval_lap_time"] > 0)
  result["eval_lap_time"] = jnp.sum(out["eval_lap_time"]) / jnp.maximum(lapped, 1)
  return result


def make_evaluate(config, agent, eval_env, random_env=None) -> Callable:
  """TrainState -> eval metrics of config.eval_episodes deterministic episodes (no noise, all sensors):
  the first from the fixed start of eval_env, the others from random starts of random_env (PRNGKey(1)).
  Besides the logged eval_* means, `eval_lapped` (1 for an episode that drove a lap, else 0; its
  mean over the episodes is the fraction that lapped) is what stop_when_lapped reads; it is not logged.
  The episodes run until the last of them has ended (rollout.run_until_done), eval_max_steps at
  most: an evaluation whose cars all leave the track early costs their steps only."""
  full = jnp.ones((len(config.sensors),), bool)
  extra = config.eval_episodes - 1
  if extra and random_env is None:
    raise ValueError("eval_episodes > 1 needs random_env, an eval env with random starts")

  rollout = make_rollout(eval_env, lambda train_state, state: agent.act(train_state, state.obs, full), freeze=True)

  def drive(step, train_state: TrainState, start) -> dict:
    final, _ = run_until_done(step, train_state, start, config.eval_max_steps)
    return dict(
      eval_return=final.ret,
      eval_laps=final.last["laps"],
      eval_lap_time=final.first_lap_time,
      eval_progress=final.last["progress"],
      eval_steps=final.steps.astype(jnp.float32),
      eval_lapped=(final.first_lap_time > 0).astype(jnp.float32),
    )

  def starts() -> State:
    fixed = jax.tree_util.tree_map(lambda x: x[None], eval_env.reset(jax.random.PRNGKey(0)))
    if not extra:
      return fixed
    random = jax.vmap(random_env.reset)(jax.random.split(jax.random.PRNGKey(1), extra))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), fixed, random)

  def episodes(train_state: TrainState) -> dict:
    step = jax.vmap(rollout.step, in_axes=(None, 0))
    return drive(step, train_state, jax.vmap(rollout.start)(starts()))

  def evaluate(train_state: TrainState) -> dict:
    if not extra:
      return drive(rollout.step, train_state, rollout.start(eval_env.reset(jax.random.PRNGKey(0))))
    return episode_means(episodes(train_state))

  evaluate.starts, evaluate.episodes = starts, episodes  # leading axis eval_episodes (tests)
  return evaluate
