"""Gymnasium adapter: the API checker on one car, vector rollouts with both autoreset modes, seeding.

Cheap sensors on the tiny track (physical + laser; one small camera case); episodes
of MAX_STEPS steps from random starts, so that autoreset happens within a short rollout.
"""

import subprocess
import sys
import warnings

import gymnasium  # the dev extra installs it
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from mjx_racer import gym as racer_gym

NUM_ENVS = 4
MAX_STEPS = 5
SENSORS = ("physical", "laser")
OPTIONS = dict(max_steps=MAX_STEPS, random_start=True)


@pytest.fixture(scope="module")
def single():
  return racer_gym.make_env("tiny", SENSORS, **OPTIONS)


@pytest.fixture(scope="module")
def vector():
  return racer_gym.make_vector_env("tiny", SENSORS, NUM_ENVS, **OPTIONS)


def assert_obs_equal(a, b):
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def rollout(envs, steps, seed=0):
  """Random actions; returns the list of (obs, reward, terminated, truncated, info) per step."""
  envs.action_space.seed(seed)
  return [envs.step(envs.action_space.sample()) for _ in range(steps)]


def test_import_without_gymnasium():
  code = (
    "import sys; sys.modules['gymnasium'] = None\n"
    "import mjx_racer\n"
    "try:\n    import mjx_racer.gym\nexcept ImportError as e:\n    print('ImportError:', e)\n"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  assert "ImportError:" in out.stdout and "pip install 'mjx_racer[gym]'" in out.stdout


def test_env_checker_passes_without_warnings(single):
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    check_env(single, skip_render_check=True)
  # the physical sensor (velocities, wheel spins) has no finite bounds; every other warning is a defect
  messages = [str(w.message) for w in caught]
  unexpected = [m for m in messages if "WARN" in m and "infinity" not in m]
  assert unexpected == []


def test_spaces(vector, single):
  assert set(vector.single_observation_space.spaces) == set(SENSORS)
  laser = vector.single_observation_space["laser"]
  assert laser.shape == (4, 19) and laser.dtype == np.float32
  assert laser.low.min() == 0 and laser.high.max() == vector.env.lidar_range
  assert vector.single_observation_space["physical"].shape == (10,)
  assert vector.observation_space["laser"].shape == (NUM_ENVS, 4, 19)
  assert vector.action_space.shape == (NUM_ENVS, 2) and vector.action_space.dtype == np.float32
  assert single.action_space == vector.single_action_space
  assert vector.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


def test_next_step_autoreset_rollout(vector):
  envs = RecordEpisodeStatistics(vector)
  envs.reset(seed=3)
  steps = rollout(envs, 20)
  for obs, reward, terminated, truncated, info in steps:
    assert obs in vector.observation_space
    assert reward.shape == (NUM_ENVS,) and np.all(np.isfinite(reward))
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    assert info["progress"].shape == (NUM_ENVS,) and info["_progress"].all()
  # episodes of MAX_STEPS steps; the step after each end resets: reward 0, no flags
  ends = [i for i, (_, _, term, trunc, _) in enumerate(steps) if (term | trunc).any()]
  assert ends == [4, 10, 16]
  assert not any(steps[i][2].any() for i in ends) and all(steps[i][3].all() for i in ends)
  assert steps[4][4]["episode"]["l"].tolist() == [MAX_STEPS] * NUM_ENVS and steps[4][4]["_episode"].all()
  for i in (5, 11, 17):
    assert not steps[i][1].any() and not steps[i][2].any() and not steps[i][3].any()
    assert not steps[i][4]["progress"].any()
  # the autoreset episode is the one reset() would start next on each key chain
  vector.reset(seed=3)
  next_episode, _ = vector.reset()
  assert_obs_equal(steps[5][0], next_episode)


def test_same_step_autoreset_matches_next_step(vector):
  vector.reset(seed=3)
  reference = rollout(vector, MAX_STEPS + 1)  # NEXT_STEP: the episode ends at step MAX_STEPS, resets after
  same_step = racer_gym.RacerVectorEnv(vector.env, NUM_ENVS, "SameStep")
  assert same_step.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
  envs = RecordEpisodeStatistics(same_step)
  envs.reset(seed=3)
  *before, (obs, reward, terminated, truncated, info) = rollout(envs, MAX_STEPS)
  assert not any((s[2] | s[3]).any() for s in before)
  assert truncated.all() and not terminated.any()
  assert info["episode"]["l"].tolist() == [MAX_STEPS] * NUM_ENVS
  # SAME_STEP returns the next episode's first obs at once and the final one in info
  final_obs, final_reward, _, _, final_step_info = reference[MAX_STEPS - 1]
  np.testing.assert_array_equal(reward, final_reward)
  assert info["_final_obs"].all() and info["_final_info"].all()
  for i in range(NUM_ENVS):
    assert info["final_obs"][i] in vector.single_observation_space
    assert_obs_equal(info["final_obs"][i], {k: v[i] for k, v in final_obs.items()})
  np.testing.assert_array_equal(info["final_info"]["progress"], final_step_info["progress"])
  assert_obs_equal(obs, reference[MAX_STEPS][0])
  assert not info["progress"].any()


def test_seeding(vector, single):
  first, _ = vector.reset(seed=7)
  again, _ = vector.reset(seed=7)
  listed, _ = vector.reset(seed=[7, 8, 9, 10])
  assert_obs_equal(first, again)
  assert_obs_equal(first, listed)
  other, _ = vector.reset(seed=8)
  assert not np.array_equal(first["laser"], other["laser"])
  # sub-environment i of seed s is the single env of seed s + i
  for i in range(NUM_ENVS):
    obs, _ = single.reset(seed=7 + i)
    for k in obs:  # a batch of 1 and of 4 may round differently
      np.testing.assert_allclose(obs[k], first[k][i], rtol=1e-5, atol=1e-5, err_msg=k)
  assert len({bytes(first["laser"][i]) for i in range(NUM_ENVS)}) == NUM_ENVS  # random starts differ


def test_reset_mask(vector):
  vector.reset(seed=1)
  obs, *_ = vector.step(np.ones((NUM_ENVS, 2), np.float32))
  mask = np.array([True, False, True, False])
  after, _ = vector.reset(options={"reset_mask": mask})
  for i in range(NUM_ENVS):
    kept = np.array_equal(after["physical"][i], obs["physical"][i])
    assert kept != mask[i]


def test_bad_input(vector):
  for bad in (0, -2, 2.5, True, "4"):
    with pytest.raises(ValueError, match="num_envs"):
      racer_gym.make_vector_env("tiny", SENSORS, bad)
  with pytest.raises(ValueError, match="autoreset_mode"):
    racer_gym.RacerVectorEnv(vector.env, 2, "Sometimes")
  with pytest.raises(ValueError, match="sensor"):
    racer_gym.make_vector_env("tiny", ("sonar",), 2)
  with pytest.raises(gymnasium.error.ResetNeeded):
    racer_gym.RacerVectorEnv(vector.env, NUM_ENVS).step(np.zeros((NUM_ENVS, 2)))
  vector.reset(seed=0)
  with pytest.raises(ValueError, match="shape"):
    vector.step(np.zeros((NUM_ENVS + 1, 2)))
  for seed in (-1, 2**32, [1, 2], 1.5):
    with pytest.raises(ValueError, match="seed"):
      vector.reset(seed=seed)
  with pytest.raises(ValueError, match="reset option"):
    vector.reset(options={"speed": 3})
  with pytest.raises(ValueError, match="reset_mask"):
    vector.reset(options={"reset_mask": np.ones(NUM_ENVS, int)})


def test_camera_observations():
  envs = racer_gym.make_vector_env("tiny", ("camera",), 2, image_size=16)
  camera = envs.single_observation_space["camera"]
  assert camera.shape == (4, 16, 16, 3) and camera.dtype == np.uint8
  obs, _ = envs.reset(seed=0)  # reset only: compiling a camera step too would double the cost
  assert obs["camera"].dtype == np.uint8 and obs["camera"].shape == (2, 4, 16, 16, 3)
  assert obs in envs.observation_space and obs["camera"].max() > obs["camera"].min()


def test_flat_layouts_are_the_networks_channel_stack():
  """layout_obs: the laser as one vector, the camera as one image whose channel f * 3 + c is colour c
  of frame f, channels last ("flat", as networks.preprocess stacks them) or first ("flat-chw"), or
  that image as one vector ("vector")."""
  from mjx_racer.learn import networks

  rng = np.random.default_rng(0)
  obs = dict(
    physical=rng.normal(size=(2, 10)).astype(np.float32),
    laser=rng.uniform(0, 100, (2, 4, 19)).astype(np.float32),
    camera=rng.integers(0, 256, (2, 4, 16, 16, 3)).astype(np.uint8),
  )
  flat = racer_gym.layout_obs(obs, "flat")
  chw = racer_gym.layout_obs(obs, "flat-chw")
  np.testing.assert_array_equal(flat["physical"], obs["physical"])
  np.testing.assert_array_equal(flat["laser"], obs["laser"].reshape(2, 76))
  assert flat["camera"].shape == (2, 16, 16, 12) and chw["camera"].shape == (2, 12, 16, 16)
  np.testing.assert_array_equal(flat["camera"][1, 3, 5, 2 * 3 + 1], obs["camera"][1, 2, 3, 5, 1])
  np.testing.assert_array_equal(chw["camera"], flat["camera"].transpose(0, 3, 1, 2))
  vector = racer_gym.layout_obs(obs, "vector")
  assert {k: v.ndim for k, v in vector.items()} == dict(physical=2, laser=2, camera=2)
  np.testing.assert_array_equal(vector["camera"], flat["camera"].reshape(2, 16 * 16 * 12))
  scaled = np.asarray(networks.preprocess("camera", obs["camera"]))
  np.testing.assert_allclose(scaled * 255.0, flat["camera"].astype(np.float32), atol=1e-3)
  assert racer_gym.layout_obs(obs, "stacked") is obs
  with pytest.raises(ValueError, match="layout"):
    racer_gym.make_vector_env("tiny", SENSORS, 2, layout="nchw")


def test_flat_layout_env_passes_the_checker_and_matches_the_stacked_one(vector):
  envs = racer_gym.RacerVectorEnv(vector.env, NUM_ENVS, layout="flat")
  assert envs.single_observation_space["laser"].shape == (76,)
  flat, _ = envs.reset(seed=2)
  stacked, _ = vector.reset(seed=2)
  assert flat in envs.observation_space
  assert_obs_equal(flat, racer_gym.layout_obs(stacked, "flat"))
  as_vectors = racer_gym.RacerVectorEnv(vector.env, NUM_ENVS, layout="vector")
  obs, _ = as_vectors.reset(seed=2)
  assert obs in as_vectors.observation_space
  assert_obs_equal(obs, racer_gym.layout_obs(stacked, "vector"))
  single = racer_gym.RacerGymEnv(vector.env, layout="flat")
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    check_env(single, skip_render_check=True)
  assert [m for m in map(str, (w.message for w in caught)) if "WARN" in m and "infinity" not in m] == []
