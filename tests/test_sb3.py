"""Stable-Baselines3 adapter (mjx_racer.sb3): SB3's checker, the VecEnv's semantics against the
Gymnasium vector env, VecMonitor's episode statistics, and SB3's PPO and SAC and sbx's SAC run for
real on the tiny track.

SB3 needs torch, which `make test` does not install: these tests are skipped there and run by
`make test-sb3` (its own venv with the `sb3` extra).
"""

import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from mjx_racer import gym as racer_gym, sb3  # noqa: E402

NUM_ENVS = 4
MAX_STEPS = 5
SENSORS = ("physical", "laser")
OPTIONS = dict(max_steps=MAX_STEPS, random_start=True)


@pytest.fixture(scope="module")
def vec():
  return sb3.make_vec_env("tiny", SENSORS, NUM_ENVS, **OPTIONS)


def _actions(steps, seed=0):
  return np.random.default_rng(seed).uniform(-1, 1, (steps, NUM_ENVS, 2)).astype(np.float32)


def _step(env, actions):
  env.step_async(actions)
  return env.step_wait()


def test_sb3_checker_passes_without_warnings_on_the_flat_layout():
  env = racer_gym.make_env("tiny", ("physical", "laser", "camera"), layout="flat", max_steps=20)
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    check_env(env)
  assert [str(w.message) for w in caught] == []
  assert env.observation_space["camera"].shape == (64, 64, 12)


def test_vec_env_has_sb3_semantics(vec):
  """dones = terminated | truncated, the next episode's obs at once, the last one in
  terminal_observation, TimeLimit.truncated for time limits, metrics in every info."""
  gym_envs = racer_gym.RacerVectorEnv(vec.env, NUM_ENVS, "SameStep", layout="flat")
  vec.seed(11)
  obs = vec.reset()
  reference, _ = gym_envs.reset(seed=11)
  for k in obs:
    np.testing.assert_array_equal(obs[k], reference[k], err_msg=k)
  assert len(vec.reset_infos) == NUM_ENVS and "progress" in vec.reset_infos[0]
  ended = np.zeros(NUM_ENVS, bool)
  for actions in _actions(MAX_STEPS):
    obs, rewards, dones, infos = _step(vec, actions)
    ref_obs, ref_rewards, terminated, truncated, ref_info = gym_envs.step(actions)
    np.testing.assert_array_equal(rewards, ref_rewards.astype(np.float32))
    np.testing.assert_array_equal(dones, terminated | truncated)
    ended |= dones
    assert rewards.dtype == np.float32 and len(infos) == NUM_ENVS
    for i in range(NUM_ENVS):
      for k in obs:
        np.testing.assert_array_equal(obs[k][i], ref_obs[k][i])
      if dones[i]:
        final = ref_info["final_obs"][i]
        assert all(np.array_equal(infos[i]["terminal_observation"][k], final[k]) for k in final)
        assert infos[i]["TimeLimit.truncated"] == bool(truncated[i] and not terminated[i])
        assert infos[i]["progress"] == ref_info["final_info"]["progress"][i]
      else:
        assert "terminal_observation" not in infos[i] and infos[i]["progress"] == ref_info["progress"][i]
  assert ended.all()  # every first episode has hit max_steps by now, if it did not end before
  assert any(info["TimeLimit.truncated"] for info in infos)


def test_seeding_and_bad_input(vec):
  vec.seed(3)
  first = vec.reset()
  vec.seed(3)
  again = vec.reset()
  other = vec.reset()  # the seeds are used once: the key chains go on
  np.testing.assert_array_equal(first["laser"], again["laser"])
  assert not np.array_equal(first["laser"], other["laser"])
  vec.set_options({"speed": 3})
  with pytest.raises(ValueError, match="reset options"):
    vec.reset()
  vec._reset_options()
  with pytest.raises(ValueError, match="layout"):
    sb3.make_vec_env("tiny", SENSORS, 2, layout="nchw")
  with pytest.raises(ValueError, match="num_envs"):
    sb3.make_vec_env("tiny", SENSORS, 0)
  assert vec.env_is_wrapped(object) == [False] * NUM_ENVS
  assert vec.get_attr("render_mode", [0, 1]) == [None, None]
  assert vec.get_attr("action_size") == [2] * NUM_ENVS


def test_vec_monitor_counts_the_envs_own_episodes(vec):
  monitor = VecMonitor(vec)
  vec.seed(5)
  monitor.reset()
  returns, lengths = np.zeros(NUM_ENVS), np.zeros(NUM_ENVS, int)
  episodes = []
  for actions in _actions(3 * MAX_STEPS + 2, seed=1):
    _, rewards, dones, infos = _step(monitor, actions)
    returns += rewards
    lengths += 1
    for i in np.flatnonzero(dones):
      episodes.append((i, returns[i], lengths[i]))
      assert infos[i]["episode"]["l"] == lengths[i]
      assert infos[i]["episode"]["r"] == pytest.approx(returns[i], rel=1e-5)
      returns[i], lengths[i] = 0.0, 0
  assert monitor.episode_count == len(episodes) >= 3 * NUM_ENVS


def test_ppo_and_sac_learn_a_few_hundred_steps(vec):
  env = VecMonitor(vec)
  ppo = PPO("MultiInputPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
  ppo.learn(256)
  assert ppo.num_timesteps >= 256 and len(ppo.ep_info_buffer) > 0
  sac = SAC("MultiInputPolicy", env, learning_starts=64, batch_size=32, buffer_size=2000, seed=0, device="cpu")
  sac.learn(192)
  assert sac.num_timesteps >= 192 and sac._n_updates > 0


def test_ppo_reads_the_camera_with_its_cnn():
  env = VecMonitor(sb3.make_vec_env("tiny", ("physical", "camera"), 2, max_steps=20))
  ppo = PPO("MultiInputPolicy", env, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
  assert type(ppo.policy.features_extractor.extractors["camera"]).__name__ == "NatureCNN"
  ppo.learn(32)
  assert ppo.num_timesteps >= 32


def test_sbx_sac_runs_on_the_flat_layout(vec):
  sbx = pytest.importorskip("sbx")
  model = sbx.SAC("MultiInputPolicy", VecMonitor(vec), learning_starts=32, batch_size=32, buffer_size=1000, seed=0)
  model.learn(96)
  assert model.num_timesteps >= 96 and len(model.ep_info_buffer) > 0


def test_sbx_sac_runs_with_the_camera_on_the_vector_layout():
  """sbx's Dict support concatenates the entries, so every one must be a vector: its MLP then reads
  the camera's raw pixels."""
  sbx = pytest.importorskip("sbx")
  env = VecMonitor(sb3.make_vec_env("tiny", ("physical", "laser", "camera"), 2, layout="vector", max_steps=20))
  assert env.observation_space["camera"].shape == (64 * 64 * 12,)
  model = sbx.SAC("MultiInputPolicy", env, learning_starts=16, batch_size=16, buffer_size=200, seed=0)
  model.learn(48)
  assert model.num_timesteps >= 48 and len(model.ep_info_buffer) > 0
  obs = env.reset()
  assert model.predict(obs, deterministic=True)[0].shape == (2, 2)


def test_evaluate_model_drives_mjx_racer_evals_starts(vec):
  import jax

  from mjx_racer.sim.env import make_env

  model = SAC("MultiInputPolicy", VecMonitor(vec), learning_starts=32, batch_size=32, buffer_size=1000, seed=0)
  model.learn(64)
  steps, options = 12, dict(stall_steps=5)
  result = sb3.evaluate_model(model, SENSORS, ["tiny"], episodes=3, max_steps=steps, env_options=options)
  cell = result["tracks"]["tiny"]["0"]["physical+laser"]["raw"]
  # episode e by hand: the brax env reset with the key `mjx-racer eval --seed 0` gives episode e
  env = make_env("tiny", SENSORS, max_steps=steps, random_start=True, **options)
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  key_episodes = jax.random.split(jax.random.PRNGKey(0))[0]
  for e in range(3):
    state = reset(jax.random.split(jax.random.fold_in(key_episodes, e), 3)[0])
    for _ in range(steps):
      obs = racer_gym.layout_obs({k: np.asarray(v)[None] for k, v in state.obs.items()}, "flat")
      state = step(state, model.predict(obs, deterministic=True)[0][0])
      if state.done:
        break
    assert cell["progress"][0][e] == pytest.approx(float(state.metrics["progress"]), abs=1e-3)
    assert cell["off_track"][0][e] == float(state.metrics["off_track"])
  assert (
    sb3.evaluate_model(model, SENSORS, ["tiny"], episodes=3, max_steps=steps, env_options=options)["tracks"]
    == result["tracks"]
  )
