"""Lidar vs mujoco.mj_ray on the full scene (env.to_mujoco) at random on-track poses."""

import math

import jax
import mujoco
import numpy as np

from conftest import BATCH, place, random_poses, unbatch, zeros_action

N_BEAMS = 19
WALLS_ONLY = np.array([0, 1, 0, 0, 0, 0], np.uint8)  # geom group 1


def mj_lidar(m, d, max_range: float) -> np.ndarray:
  """Reference ranges (19,): beams -90..90 deg about the lidar site's +z from its +x axis, walls only."""
  site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "lidar")
  origin, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3)
  out = np.empty(N_BEAMS)
  geomid = np.zeros(1, np.int32)
  for k, a in enumerate(np.radians(np.linspace(-90.0, 90.0, N_BEAMS))):
    vec = rot @ np.array([math.cos(a), math.sin(a), 0.0])
    t = mujoco.mj_ray(m, d, origin, vec, WALLS_ONLY, 1, -1, geomid)
    out[k] = max_range if t < 0 or t > max_range else t
  return out


def _compare(compiled, reset_state, n_poses: int, seed: int, laser_of):
  env = compiled.env
  assert env.lidar_range > 0
  ours, ref = [], []
  for chunk in range(0, n_poses, BATCH):
    poses = random_poses(env.track, BATCH, seed + chunk)
    state = compiled.step(place(reset_state, env, poses), zeros_action())
    lasers = np.asarray(laser_of(state))
    for b in range(min(BATCH, n_poses - chunk)):
      m, d = env.to_mujoco(unbatch(state, b))
      ours.append(lasers[b])
      ref.append(mj_lidar(m, d, env.lidar_range))
  return np.array(ours), np.array(ref)


def _check(ours, ref, max_range):
  assert ours.shape == ref.shape and ours.shape[1] == N_BEAMS
  assert np.all(np.isfinite(ours)) and ours.max() <= max_range + 1e-4 and ours.min() > 0.0
  assert np.mean(ref < max_range) > 0.5, "most beams should hit a wall, or the check is vacuous"
  err = np.abs(ours - ref)
  worst = np.unravel_index(np.argmax(err), err.shape)
  assert err.max() <= 0.01, (
    f"lidar differs from mj_ray by {err.max():.3f} m at pose {worst[0]}, "
    f"beam {worst[1]}: ours {ours[worst]:.3f}, mj_ray {ref[worst]:.3f}"
  )


def test_lidar_matches_mj_ray_on_tiny(tiny, tiny_reset_state):
  ours, ref = _compare(tiny, tiny_reset_state, 48, seed=1, laser_of=lambda s: s.obs["laser"][:, 0])
  _check(ours, ref, tiny.env.lidar_range)


def test_lidar_matches_mj_ray_on_oval_through_brax_wrappers(oval):
  reset_state = oval.reset(jax.random.split(jax.random.PRNGKey(3), BATCH))
  ours, ref = _compare(oval, reset_state, 48, seed=2, laser_of=lambda s: s.obs["laser"][:, 0])
  _check(ours, ref, oval.env.lidar_range)


def test_lidar_ring_is_newest_first(tiny, tiny_reset_state):
  """After one step row 0 is the new scan and rows 1..3 still hold the reset scan."""
  state = tiny.step(place(tiny_reset_state, tiny.env, random_poses(tiny.env.track, BATCH, 7)), zeros_action())
  ring, before = np.asarray(state.obs["laser"]), np.asarray(tiny_reset_state.obs["laser"])
  np.testing.assert_array_equal(ring[:, 1:], before[:, :3])
  assert np.abs(ring[:, 0] - before[:, 0]).max() > 0.5  # the car moved, so the scan changed
