"""Tests for mjx_racer.evaluation.rollout: the scanned, done-masked episode against a Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.evaluation import rollout
from mjx_racer.sim.env import make_env

pytestmark = pytest.mark.slow  # docs/commands.md: `make test-all`

STEPS = 60


def _act(params, state):
  """Full throttle, steering `params`: the car leaves the tiny track before STEPS."""
  return jnp.stack([params, jnp.ones(())])


@pytest.mark.parametrize("freeze", [False, True])
def test_scanned_rollout_matches_a_python_loop_masked_after_done(freeze):
  env = make_env("tiny", ("physical",), max_steps=STEPS, random_start=False)
  sigma = jnp.float32(0.3)
  observe = lambda params, key, obs: dict(obs, physical=obs["physical"] + sigma * jax.random.normal(key, (10,)))
  record = lambda params, before, nxt: (before.alive, nxt.reward)
  episode = rollout.make_rollout(env, _act, observe, record, freeze=freeze)
  key = jax.random.PRNGKey(3)
  start = env.reset(jax.random.PRNGKey(0))
  final, (alive, rewards) = jax.jit(lambda p: rollout.run(episode.step, p, episode.start(start, key), STEPS))(0.8)

  step = jax.jit(env.step)
  state, ret, steps, done_at, last, done_state = start, 0.0, 0, None, None, None
  for t in range(STEPS):  # the same episode by hand: keys split as documented, nothing summed after done
    key, key_obs = jax.random.split(key)
    state = step(state, _act(0.8, state))
    state = state.replace(obs=observe(None, key_obs, state.obs))
    if done_at is None:
      ret, steps, last, done_state = ret + float(state.reward), steps + 1, dict(state.metrics), state
      done_at = t if float(state.done) else None
  assert done_at is not None and done_at < STEPS - 10, done_at  # the masking is exercised
  assert int(final.steps) == steps == done_at + 1 and not bool(final.alive)
  np.testing.assert_allclose(float(final.ret), ret, rtol=1e-5)
  for name in rollout.EPISODE_METRICS:
    assert float(final.last[name]) == float(last[name]), name
  assert np.asarray(alive).sum() == steps and np.asarray(alive)[:steps].all()
  np.testing.assert_allclose(np.asarray(rewards)[:steps].sum(), ret, rtol=1e-5)
  # freeze: the state of the done step; else the state stepped on to the end (the car kept moving)
  assert not np.allclose(np.asarray(done_state.obs["physical"]), np.asarray(state.obs["physical"]))
  expected = done_state if freeze else state
  np.testing.assert_allclose(np.asarray(final.state.obs["physical"]), np.asarray(expected.obs["physical"]), rtol=1e-5)
  assert float(final.first_lap_time) == 0.0


def test_a_batch_run_until_done_reports_the_scanned_frozen_batch_and_stops_after_its_last_episode():
  env = make_env("tiny", ("physical",), max_steps=STEPS, random_start=False)
  episode = rollout.make_rollout(env, _act, freeze=True)
  steering = jnp.array([0.8, 0.4, -0.6])  # three cars that leave the track at different steps
  starts = jax.vmap(lambda _: episode.start(env.reset(jax.random.PRNGKey(0))))(steering)
  step = jax.vmap(episode.step)

  scanned = jax.jit(lambda p: rollout.run(step, p, starts, STEPS)[0])(steering)
  final, loops = jax.jit(lambda p: rollout.run_until_done(step, p, starts, STEPS))(steering)
  steps = np.asarray(scanned.steps)
  assert not np.any(np.asarray(scanned.alive)) and len(set(steps)) == 3 and steps.max() < STEPS - 10, steps
  assert int(loops) == steps.max()  # the loop ended with its longest episode, not at STEPS
  for name, a, b in (("steps", final.steps, scanned.steps), ("ret", final.ret, scanned.ret)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, err_msg=name)
  for name in rollout.EPISODE_METRICS:
    np.testing.assert_allclose(np.asarray(final.last[name]), np.asarray(scanned.last[name]), rtol=1e-6, err_msg=name)
  np.testing.assert_allclose(
    np.asarray(final.state.obs["physical"]), np.asarray(scanned.state.obs["physical"]), rtol=1e-5
  )

  short, loops = jax.jit(lambda p: rollout.run_until_done(step, p, starts, 5))(steering)  # none has ended by 5
  assert int(loops) == 5 and np.all(np.asarray(short.alive)) and np.all(np.asarray(short.steps) == 5)
