"""Composable sensor corruptions for the robustness experiments: Gaussian noise and sensor failure.

Both are brax Wrappers around a single (unbatched) environment, so they compose
with brax's VmapWrapper / EpisodeWrapper / AutoResetWrapper and with jax.vmap;
each environment carries its own key and failure state in `state.info`.

    env = SensorFailure(SensorNoise(make_env("testing"), {"laser": 0.5}), mode="random")

SensorFailure draws the working-sensor set at reset and again whenever an
episode ends (put it outside AutoResetWrapper so the new set applies to the new
episode's first observation).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper

from mjx_racer.learn import sensor_dropout


class SensorNoise(Wrapper):
  """Adds N(0, sigma^2) noise to each observed sensor, per step.

  sigma is per sensor, in the sensor's units: meters (laser), raw physical
  units, and 0..255 intensity steps for the camera (rounded and clipped to uint8).
  """

  def __init__(self, env: Env, sigma: Mapping[str, float]):
    super().__init__(env)
    sensors = tuple(env.observation_size)
    bad = [k for k in sigma if k not in sensors]
    if bad:
      raise ValueError(f"noise for sensor {bad[0]!r}, which the env does not observe ({', '.join(sensors)})")
    neg = [k for k, v in sigma.items() if not (np.isfinite(v) and v >= 0)]
    if neg:
      raise ValueError(f"noise sigma for {neg[0]!r} must be finite and >= 0, got {sigma[neg[0]]}")
    self.sigma = {k: float(v) for k, v in sigma.items() if v > 0}

  def reset(self, rng: jax.Array) -> State:
    key_env, key_noise = jax.random.split(rng)
    state = self.env.reset(key_env)
    state.info["noise_key"] = key_noise
    return self._corrupt(state)

  def step(self, state: State, action: jax.Array) -> State:
    return self._corrupt(self.env.step(state, action))

  def _corrupt(self, state: State) -> State:
    key, key_noise = jax.random.split(state.info["noise_key"])
    info = dict(state.info, noise_key=key)
    return state.replace(obs=add_noise(key_noise, state.obs, self.sigma), info=info)


class SensorFailure(Wrapper):
  """Failed sensors read zeros.

  mode="fixed": the sensors in `failed` are always off.
  mode="random": each episode draws the set of working sensors from the
  categorical over non-empty subsets (sensor_dropout's configurations; uniform
  unless `probs` is given), so at least one sensor always works.
  """

  def __init__(
    self, env: Env, mode: str = "random", failed: Sequence[str] = (), probs: Optional[Sequence[float]] = None
  ):
    super().__init__(env)
    self.sensors = tuple(env.observation_size)
    if mode not in ("fixed", "random"):
      raise ValueError(f"failure mode must be 'fixed' or 'random', got {mode!r}")
    bad = [k for k in failed if k not in self.sensors]
    if bad:
      raise ValueError(f"cannot fail sensor {bad[0]!r}; the env observes {', '.join(self.sensors)}")
    if mode == "fixed" and len(set(failed)) >= len(self.sensors):
      raise ValueError("failing every sensor leaves the policy blind; keep at least one working")
    self.mode = mode
    self.fixed_ok = jnp.asarray([k not in failed for k in self.sensors])
    self.probs = jnp.asarray(sensor_dropout.config_probs(len(self.sensors), probs))

  def reset(self, rng: jax.Array) -> State:
    key_env, key_fail = jax.random.split(rng)
    state = self.env.reset(key_env)
    key, ok = self._draw(key_fail)
    return self._apply(state.replace(info=dict(state.info, failure_key=key, sensor_ok=ok)))

  def step(self, state: State, action: jax.Array) -> State:
    state = self.env.step(state, action)
    key, ok = self._draw(state.info["failure_key"])
    ok = jnp.where(state.done > 0, ok, state.info["sensor_ok"])
    return self._apply(state.replace(info=dict(state.info, failure_key=key, sensor_ok=ok)))

  def _draw(self, key):
    key, key_draw = jax.random.split(key)
    if self.mode == "fixed":
      return key, self.fixed_ok
    return key, sensor_dropout.sample_masks(key_draw, self.probs, 1)[0]

  def _apply(self, state: State) -> State:
    return state.replace(obs=fail_sensors(state.obs, self.sensors, state.info["sensor_ok"]))


def add_noise(key: jax.Array, obs: Mapping[str, jax.Array], sigma: Mapping[str, jax.Array]) -> dict:
  """Adds N(0, sigma^2) to obs[name] for each name in sigma (SensorNoise's corruption, as a pure function).

  Args:
    key: PRNG key.
    obs: obs dict keyed by sensor.
    sigma: {sensor: scalar sigma} in the sensor's units; values may be traced (0 leaves floats exact).
  Returns:
    The obs dict with the same dtypes; uint8 (camera) noise is rounded and clipped to 0..255.
  """
  obs = dict(obs)
  for k, (name, s) in zip(jax.random.split(key, max(len(sigma), 1)), sigma.items()):
    x = obs[name]
    noisy = x.astype(jnp.float32) + s * jax.random.normal(k, x.shape)
    if x.dtype == jnp.uint8:
      noisy = jnp.clip(jnp.round(noisy), 0, 255)
    obs[name] = noisy.astype(x.dtype)
  return obs


def fail_sensors(obs: Mapping[str, jax.Array], sensors: Sequence[str], ok: jax.Array) -> dict:
  """Failed sensors read zeros (SensorFailure's corruption, as a pure function).

  Args:
    obs: obs dict keyed by sensor.
    sensors: the M sensor names in mask order.
    ok: (M,) bool, True = the sensor works; may be traced.
  Returns:
    The obs dict with obs[sensors[i]] zeroed where ok[i] is False; a sensor the obs lacks stays out.
  """
  return {k: jnp.where(ok[i], obs[k], jnp.zeros_like(obs[k])) for i, k in enumerate(sensors) if k in obs}
