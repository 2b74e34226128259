"""The training carry of one seed (everything training changes) and its initial value.

Keys: seed k starts from fold_in(PRNGKey(S), k); the carry's key is split at each
step and the used halves are never stored back, so a run resumed from a checkpoint
(taken at a chunk boundary) continues bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mjx_racer.learn import replay
from mjx_racer.learn.agents import TrainState
from mjx_racer.sim import spec
from mjx_racer.training import acting, config as config_lib
from mjx_racer.types import PRNGKey


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
  """Everything one seed's training changes (the lax.scan carry; checkpointed whole).

  Attributes:
    train_state: agent parameters, targets, optimizer and batch-norm state.
    buffer: replay ring buffer.
    env_state: brax State of the N envs (leading dim N).
    ou: (N, 2) Ornstein-Uhlenbeck state per env.
    mask: (N, M) bool acting dropping configuration per env (fixed for an episode).
    is_first: (N,) bool, env_state.obs is the first observation of its episode.
    episode_return: (N,) return of the running episode.
    last_return: (N,) return of each env's last completed episode.
    last_laps: (N,) laps of each env's last completed episode.
    last_progress: (N,) meters driven in each env's last completed episode.
    episodes: (N,) int32 completed episodes per env.
    key: PRNG key (split before every use).
  """

  train_state: TrainState
  buffer: replay.ReplayBuffer
  env_state: State
  ou: jax.Array
  mask: jax.Array
  is_first: jax.Array
  episode_return: jax.Array
  last_return: jax.Array
  last_laps: jax.Array
  last_progress: jax.Array
  episodes: jax.Array
  key: PRNGKey


def seed_keys(config: config_lib.TrainConfig) -> jax.Array:
  """(K, 2) uint32 keys; seed k gets fold_in(PRNGKey(S), k)."""
  base = jax.random.PRNGKey(config.seed)
  return jnp.stack([jax.random.fold_in(base, k) for k in range(config.seeds)])


def make_init(config, agent, env) -> Callable:
  """key -> Carry of one seed."""
  n = config.num_envs

  def init_carry(key: PRNGKey) -> Carry:
    key, key_agent, key_env, key_mask = jax.random.split(key, 4)
    env_state = jax.vmap(env.reset)(jax.random.split(key_env, n))
    example = jax.tree_util.tree_map(lambda x: x[0], env_state.obs)
    zeros = jnp.zeros((n,), jnp.float32)
    return Carry(
      train_state=agent.init(key_agent),
      buffer=replay.init(
        config_lib.per_env_capacity(config), n, example, history_slots=config_lib.history_slots(config)
      ),
      env_state=env_state,
      ou=jnp.zeros((n, spec.ACTION_SIZE), jnp.float32),
      mask=acting.acting_masks(config, key_mask, n),
      is_first=jnp.ones((n,), bool),
      episode_return=zeros,
      last_return=zeros + jnp.nan,
      last_laps=zeros + jnp.nan,
      last_progress=zeros + jnp.nan,
      episodes=jnp.zeros((n,), jnp.int32),
      key=key,
    )

  return init_carry
