"""How the envs act while training: the randomness of one vectorized step and the exploring action.

Exploration: OU noise per env (theta, sigma, long-run accelerator mean
`ou_mean_accel`), scaled by a linear decay from noise_start to noise_end; on top, with
probability `brake_prob` per env and step, the accelerator is replaced by a uniform brake in
[-1, 0] (a saturated throttle is never lifted into braking by additive noise); with
`brake_anneal` that probability decays with the noise scale.
Sensor Dropout while acting: one dropping configuration per env per EPISODE,
drawn from P at every reset (the updates draw their own per-sample masks).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjx_racer.learn import exploration, sensor_dropout
from mjx_racer.sim import spec
from mjx_racer.training import config as config_lib
from mjx_racer.types import PRNGKey


def acting_masks(config, key: PRNGKey, n: int) -> jax.Array:
  """(n, M) acting masks: a Sensor Dropout configuration per env, else all sensors on."""
  m = len(config.sensors)
  if config.agent.dropout != "sensor":
    return sensor_dropout.all_on(n, m)
  return sensor_dropout.sample_masks(key, config_lib.dropout_probs(config), n)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepDraws:
  """The randomness of one vectorized step, drawn for all N envs at once (global arrays split over
  devices with the envs, so env i gets the same numbers on any device count).

  Attributes:
    ou: (N, 2) Ornstein-Uhlenbeck state after this step's increment.
    noise: (N, 2) exploration noise (OU state times the decayed scale).
    uniform: (N, 2) warm-up actions, uniform in [-1, 1].
    brake: (N,) bool, exploration brakes this env this step (probability config.brake_prob, times
      noise_scale / noise_start with config.brake_anneal).
    brake_level: (N,) accelerator value of such a step, uniform in [-1, 0].
    reset_keys: (N, 2) key of each env's reset should this step end its episode.
    masks: (N, M) bool acting dropping configuration of the episode such a reset starts.
  """

  ou: jax.Array
  noise: jax.Array
  uniform: jax.Array
  brake: jax.Array
  brake_level: jax.Array
  reset_keys: jax.Array
  masks: jax.Array


def make_draws(config, ou: jax.Array, t, key: PRNGKey) -> StepDraws:
  """This step's StepDraws for all N envs (t = global vectorized step)."""
  n = config.num_envs
  key_noise, key_random, key_reset, key_mask, key_brake, key_level = jax.random.split(key, 6)
  scale = exploration.noise_scale(t * n, config.noise_start, config.noise_end, config.noise_decay_steps)
  mean = jnp.array([0.0, config.ou_mean_accel], jnp.float32)
  ou, noise = exploration.ou_step(ou, key_noise, config.ou_theta, config.ou_sigma, scale, mean)
  if config.brake_prob > 0:
    rate = config.brake_prob * (scale / config.noise_start if config.brake_anneal else 1.0)
    brake = jax.random.bernoulli(key_brake, rate, (n,))
    brake_level = jax.random.uniform(key_level, (n,), minval=-1.0, maxval=0.0)
  else:  # static: brake exploration off costs no draws
    brake, brake_level = jnp.zeros((n,), bool), jnp.zeros((n,), jnp.float32)
  uniform = jax.random.uniform(key_random, (n, spec.ACTION_SIZE), minval=-1.0, maxval=1.0)
  return StepDraws(
    ou=ou,
    noise=noise,
    uniform=uniform,
    brake=brake,
    brake_level=brake_level,
    reset_keys=jax.random.split(key_reset, n),
    masks=acting_masks(config, key_mask, n),
  )


def exploration_action(policy: jax.Array, draws: StepDraws, warm: jax.Array) -> jax.Array:
  """(N, 2) acting actions: uniform during warm-up; after it the policy plus noise, clipped to
  [-1, 1], with the accelerator replaced by draws.brake_level where draws.brake."""
  explore = jnp.clip(policy + draws.noise, -1.0, 1.0)
  explore = explore.at[:, 1].set(jnp.where(draws.brake, draws.brake_level, explore[:, 1]))
  return jnp.where(warm, explore, draws.uniform)
