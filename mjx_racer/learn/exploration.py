"""Exploration noise of the acting policy: Ornstein-Uhlenbeck noise per env and its decaying scale.

state, noise = ou_step(state, key, theta, sigma, noise_scale(env_steps), mean)   # state (N, 2)
state = ou_reset(state, is_first)                                               # new episodes start at 0
"""

import jax
import jax.numpy as jnp

from mjx_racer.sim import spec
from mjx_racer.types import PRNGKey


def ou_init(action_size: int = spec.ACTION_SIZE) -> jax.Array:
  """OU state of ONE env: zeros (action_size,) (vmap or broadcast for many envs)."""
  return jnp.zeros((action_size,), jnp.float32)


def ou_reset(state: jax.Array, is_first: jax.Array) -> jax.Array:
  """Zeros the OU state of envs that start a new episode; is_first (...,) bool."""
  return jnp.where(jnp.asarray(is_first)[..., None], 0.0, state)


def ou_step(
  state: jax.Array,
  key: PRNGKey,
  theta: float = 0.15,
  sigma: float = 0.2,
  scale: float | jax.Array = 1.0,
  mean: float | jax.Array = 0.0,
):
  """One Ornstein-Uhlenbeck step x' = x + theta (mean - x) + sigma N(0, 1).

  Args:
    state: (..., A) OU state (any leading shape).
    key: PRNG key.
    theta: mean-reversion rate.
    sigma: noise scale of the process.
    scale: multiplies the returned noise (use `noise_scale(env_steps)`).
    mean: long-run mean of the process.

  Returns:
    (new state (..., A), noise = scale * new state (..., A)).
  """
  new = state + theta * (mean - state) + sigma * jax.random.normal(key, state.shape, state.dtype)
  return new, scale * new


def noise_scale(env_steps: jax.Array, start: float = 1.0, end: float = 0.1, decay_steps: int = 100_000) -> jax.Array:
  """Linear decay of the exploration-noise scale from `start` to `end` over env steps."""
  frac = jnp.clip(jnp.asarray(env_steps, jnp.float32) / decay_steps, 0.0, 1.0)
  return start + frac * (end - start)
