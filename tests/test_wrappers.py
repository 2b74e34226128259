"""Sensor noise and failure wrappers: statistics, dtypes, per-episode draws, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer import make_env
from mjx_racer.sim.wrappers import SensorFailure, SensorNoise


@pytest.fixture(scope="module")
def env():
  return make_env("tiny", ("physical", "laser"), max_steps=3)


def test_noise_has_the_requested_sigma_and_keeps_dtypes(env):
  noisy = SensorNoise(env, {"laser": 0.5})
  clean = env.reset(jax.random.PRNGKey(0))
  keys = jax.random.split(jax.random.PRNGKey(0), 64)
  # same env key for the clean and noisy reset: SensorNoise splits the key, so compare to its env half
  state = jax.jit(jax.vmap(noisy.reset))(keys)
  base = jax.jit(jax.vmap(env.reset))(jax.vmap(lambda k: jax.random.split(k)[0])(keys))
  diff = np.asarray(state.obs["laser"] - base.obs["laser"])
  assert abs(diff.std() - 0.5) < 0.03
  assert abs(diff.mean()) < 0.03
  np.testing.assert_array_equal(state.obs["physical"], base.obs["physical"])
  assert state.obs["laser"].dtype == clean.obs["laser"].dtype


def test_noise_on_camera_stays_uint8():
  env = make_env("tiny", ("camera",))
  state = jax.jit(SensorNoise(env, {"camera": 20.0}).reset)(jax.random.PRNGKey(1))
  assert state.obs["camera"].dtype == jnp.uint8


def test_noise_validation(env):
  with pytest.raises(ValueError, match="camera"):
    SensorNoise(env, {"camera": 1.0})
  with pytest.raises(ValueError, match=">= 0"):
    SensorNoise(env, {"laser": -1.0})


def test_fixed_failure_zeroes_the_sensor(env):
  state = jax.jit(SensorFailure(env, "fixed", failed=("laser",)).reset)(jax.random.PRNGKey(0))
  assert not np.any(state.obs["laser"])
  assert np.any(state.obs["physical"])
  with pytest.raises(ValueError, match="blind"):
    SensorFailure(env, "fixed", failed=("laser", "physical"))


def test_random_failure_redraws_per_episode_and_never_blinds(env):
  from brax.envs.wrappers.training import AutoResetWrapper

  wrapped = SensorFailure(AutoResetWrapper(env), "random")
  step = jax.jit(wrapped.step)
  state = jax.jit(wrapped.reset)(jax.random.PRNGKey(3))
  seen = {tuple(np.asarray(state.info["sensor_ok"]).tolist())}
  for _ in range(45):  # max_steps=3: an episode ends every third step
    nxt = step(state, jnp.zeros(2))
    ok, ok_next = np.asarray(state.info["sensor_ok"]), np.asarray(nxt.info["sensor_ok"])
    if not nxt.done:
      np.testing.assert_array_equal(ok, ok_next)  # fixed within an episode
    for i, name in enumerate(wrapped.sensors):
      if not ok_next[i]:
        assert not np.any(nxt.obs[name])
    seen.add(tuple(ok_next.tolist()))
    state = nxt
  assert all(any(s) for s in seen)
  assert len(seen) >= 3
