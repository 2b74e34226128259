"""Evaluation during training: deterministic episodes of the current policy, all sensors on."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State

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
  mean over the episodes is the fraction that lapped) is what stop_when_lapped reads; it is not logged."""
  full = jnp.ones((len(config.sensors),), bool)
  extra = config.eval_episodes - 1
  if extra and random_env is None:
    raise ValueError("eval_episodes > 1 needs random_env, an eval env with random starts")

  def episode(train_state: TrainState, start: State) -> dict:
    def eval_step(carry, _):
      state, alive, ret, first_lap = carry
      nxt = eval_env.step(state, agent.act(train_state, state.obs, full))
      ret = ret + jnp.where(alive, nxt.reward, 0.0)
      first_lap = jnp.where(alive & (nxt.metrics["laps"] >= 1) & (first_lap == 0), nxt.metrics["lap_time"],
                            first_lap)
      state = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), nxt, state)
      return (state, alive & (nxt.done == 0), ret, first_lap), alive.astype(jnp.float32)

    zero = jnp.zeros((), jnp.float32)
    init = (start, jnp.ones((), bool), zero, zero)
    (state, _, ret, first_lap), alive = jax.lax.scan(eval_step, init, None, length=config.eval_max_steps)
    return dict(eval_return=ret, eval_laps=state.pipeline_state.laps.astype(jnp.float32),
                eval_lap_time=first_lap, eval_progress=state.pipeline_state.progress,
                eval_steps=jnp.sum(alive), eval_lapped=(first_lap > 0).astype(jnp.float32))

  def starts() -> State:
    fixed = jax.tree_util.tree_map(lambda x: x[None], eval_env.reset(jax.random.PRNGKey(0)))
    if not extra:
      return fixed
    random = jax.vmap(random_env.reset)(jax.random.split(jax.random.PRNGKey(1), extra))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), fixed, random)

  def episodes(train_state: TrainState) -> dict:
    return jax.vmap(episode, in_axes=(None, 0))(train_state, starts())

  def evaluate(train_state: TrainState) -> dict:
    if not extra:
      return episode(train_state, eval_env.reset(jax.random.PRNGKey(0)))
    return episode_means(episodes(train_state))

  evaluate.starts, evaluate.episodes = starts, episodes  # leading axis eval_episodes (tests)
  return evaluate
