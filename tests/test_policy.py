"""Tests for mjx_racer.evaluation.policy: a trained run loads back as a jittable deterministic policy."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from conftest import train_run
from mjx_racer.evaluation import sweep as ev
from mjx_racer.evaluation.policy import load_policy
from mjx_racer.training import presets
from mjx_racer.sim.track import load_track

pytestmark = pytest.mark.slow  # docs/commands.md: `make test-all`

TRACK = load_track("tiny").to_json()
# All three sensors (the one camera run of the suite), Sensor Dropout, a few tiny chunks.
CAMERA = dataclasses.replace(
  presets.SMOKE,
  sensors=("physical", "laser", "camera"),
  num_envs=2,
  chunk_steps=10,
  steps=40,
  warmup_steps=20,
  buffer_capacity=40,
  updates_per_step=1,
  log_every=20,
  eval_every=0,
  checkpoint_every=40,
  batch_size=4,
  agent=dataclasses.replace(presets.SMOKE.agent, head_init_scale=1.0),
)


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
  return train_run(tmp_path_factory, CAMERA, TRACK, "camera_run")


def test_load_policy_acts_jitted_and_mask_matters(camera_run):
  policy = load_policy(camera_run)
  assert policy.sensors == ("physical", "laser", "camera")
  env = policy.make_env()
  assert env.sensors == policy.sensors and env.track.name == "tiny"
  state = jax.jit(env.reset)(jax.random.PRNGKey(1))
  act = jax.jit(policy.act)
  full = np.ones(3, bool)
  a = np.asarray(act(state.obs, full))
  assert a.shape == (2,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
  np.testing.assert_array_equal(a, np.asarray(act(state.obs, full)))  # deterministic
  b = np.asarray(act(state.obs, np.array([False, False, True])))
  assert not np.allclose(a, b), (a, b)


def test_policy_matches_checkpointed_train_state(camera_run):
  policy = load_policy(camera_run)
  leaf = jax.tree_util.tree_leaves(policy.train_state.params)[0]
  assert leaf.ndim >= 1 and np.all(np.isfinite(np.asarray(leaf)))
  assert int(policy.train_state.step) > 0  # updates happened after warmup


def test_other_track_and_bad_seed(camera_run):
  policy = load_policy(camera_run)
  assert policy.make_env("oval").track.name == "oval"
  with pytest.raises(ValueError, match="seed"):
    load_policy(camera_run, seed=3)
  with pytest.raises(ValueError, match="config.json"):
    load_policy(os.path.dirname(camera_run))


def test_a_failed_camera_left_out_of_the_obs_gives_the_same_actions(camera_run):
  policy = load_policy(camera_run)
  free_env = policy.make_env(sensors=("physical", "laser"))
  assert free_env.sensors == ("physical", "laser")
  state = jax.jit(policy.make_env().reset)(jax.random.PRNGKey(2))
  free = jax.jit(free_env.reset)(jax.random.PRNGKey(2))
  np.testing.assert_array_equal(free.obs["laser"], state.obs["laser"])  # the same start, without the frames
  act = jax.jit(policy.act)
  zeroed = dict(state.obs, camera=np.zeros_like(state.obs["camera"]))
  for mask in ([True, False, False], [False, True, False], [True, True, False]):
    np.testing.assert_allclose(act(free.obs, np.array(mask)), act(zeroed, np.array(mask)), rtol=1e-6, atol=1e-7)


def test_a_split_chunked_sweep_scores_every_episode_as_the_whole_sweep_does(camera_run):
  policies = [load_policy(camera_run)]
  kwargs = dict(
    episodes=2, noise=(0.0, "laser=0.5,camera=20"), failures="all-subsets", max_steps=12, log=lambda m: None
  )
  split = ev.evaluate(policies, split=True, **kwargs)  # 28 rows in 4 groups
  whole = ev.evaluate(policies, split=False, **kwargs)
  assert list(split["tracks"]["tiny"]) == list(whole["tracks"]["tiny"]) == ["0", "laser=0.5,camera=20"]
  for label, cells in whole["tracks"]["tiny"].items():
    assert list(split["tracks"]["tiny"][label]) == list(cells)
    for subset, cell in cells.items():
      for k in ("score", "laps", "progress", "off_track", "steps"):
        got = np.asarray(split["tracks"]["tiny"][label][subset]["raw"][k])
        np.testing.assert_allclose(
          got, np.asarray(cell["raw"][k]), rtol=1e-5, atol=1e-4, err_msg=f"{label} {subset} {k}"
        )
  noisy = whole["tracks"]["tiny"]["laser=0.5,camera=20"]
  assert noisy["camera"]["raw"]["score"] != whole["tracks"]["tiny"]["0"]["camera"]["raw"]["score"]  # the noise acts
