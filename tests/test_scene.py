"""Tests for mjx_racer.sim.scene: geom groups, a lean physics model with the full scene's body tree,
walls that follow the track boundary, and the baked ground texture."""

import mujoco
import numpy as np
import pytest

from mjx_racer.sim import scene as scene_lib
from mjx_racer.sim.track import load_track


@pytest.fixture(scope="module")
def scene():
  return scene_lib.build_scene(load_track("tiny"))


def _car_geoms(m):
  car = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")
  in_car = np.zeros(m.nbody, bool)
  for b in range(m.nbody):  # bodies are ordered parents first
    in_car[b] = b == car or (b > 0 and in_car[m.body_parentid[b]])
  return in_car[m.geom_bodyid]


def test_geom_groups(scene):
  m = scene.full
  ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
  car = _car_geoms(m)
  assert m.geom_group[ground] == 0 and m.geom_type[ground] == mujoco.mjtGeom.mjGEOM_PLANE
  assert car.sum() >= 6 and np.all(m.geom_group[car] == 2)
  walls = ~car & (np.arange(m.ngeom) != ground)
  assert walls.sum() == len(scene.walls) > 20
  assert np.all(m.geom_group[walls] == 1) and np.all(m.geom_type[walls] == mujoco.mjtGeom.mjGEOM_BOX)
  assert np.all(m.geom_bodyid[walls] == 0)  # static
  assert np.all(m.geom_group[~walls] != 1), "only walls in group 1 (the lidar sees group 1)"


def test_physics_model_is_lean_with_the_same_layout(scene):
  p, f = scene.physics, scene.full
  assert not np.any(p.geom_group == 1), "the physics model must not carry walls"
  assert p.ngeom == _car_geoms(p).sum(), "the physics model is the car alone"
  assert (p.nq, p.nv, p.nu, p.nbody, p.njnt) == (f.nq, f.nv, f.nu, f.nbody, f.njnt)
  np.testing.assert_array_equal(p.qpos0, f.qpos0)
  names = lambda m, obj, n: [mujoco.mj_id2name(m, obj, i) for i in range(n)]
  for obj, n in (
    (mujoco.mjtObj.mjOBJ_JOINT, p.njnt),
    (mujoco.mjtObj.mjOBJ_BODY, p.nbody),
    (mujoco.mjtObj.mjOBJ_ACTUATOR, p.nu),
  ):
    assert names(p, obj, n) == names(f, obj, n)
  np.testing.assert_array_equal(p.jnt_qposadr, f.jnt_qposadr)
  np.testing.assert_array_equal(p.jnt_dofadr, f.jnt_dofadr)
  np.testing.assert_allclose(p.body_mass, f.body_mass)
  assert p.opt.timestep == f.opt.timestep


def test_same_qpos_gives_the_same_kinematics_in_both_models(scene):
  """A state of one model is a state of the other: forward kinematics agree at a random pose."""
  p, f = scene.physics, scene.full
  dp, df = mujoco.MjData(p), mujoco.MjData(f)
  rng = np.random.default_rng(0)
  qpos = p.qpos0.copy()
  qpos[:3] = [12.0, 3.0, 0.7]  # x, y, yaw of the planar chassis
  qpos[3:] = rng.uniform(-0.4, 0.4, p.nq - 3)
  dp.qpos[:], df.qpos[:] = qpos, qpos
  mujoco.mj_kinematics(p, dp)
  mujoco.mj_kinematics(f, df)
  np.testing.assert_allclose(dp.xpos, df.xpos, atol=1e-9)
  np.testing.assert_allclose(dp.xmat, df.xmat, atol=1e-9)
  for obj, attr in ((mujoco.mjtObj.mjOBJ_SITE, "site_xpos"), (mujoco.mjtObj.mjOBJ_CAMERA, "cam_xpos")):
    name = "lidar" if obj == mujoco.mjtObj.mjOBJ_SITE else "front"
    i, j = mujoco.mj_name2id(p, obj, name), mujoco.mj_name2id(f, obj, name)
    assert i >= 0 and j >= 0, name
    np.testing.assert_allclose(getattr(dp, attr)[i], getattr(df, attr)[j], atol=1e-9)


def test_walls_follow_the_boundary(scene):
  """Every boundary point pushed WALL_OFFSET outward lies within WALL_TOLERANCE of a wall face."""
  track = scene.track
  a, b = scene.walls[:, 0], scene.walls[:, 1]
  for side in (1, -1):
    pts = track.boundary(side, scene_lib.WALL_OFFSET)
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", pts[:, None] - a[None], ab) / np.einsum("kd,kd->k", ab, ab), 0.0, 1.0)
    dist = np.linalg.norm(pts[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)
    assert dist.max() <= scene_lib.WALL_TOLERANCE + 1e-6, f"side {side}: wall {dist.max():.3f} m off"
  half = 0.5 * track.width + scene_lib.WALL_OFFSET
  mid = 0.5 * (a + b)
  nearest = np.min(np.linalg.norm(mid[:, None] - track.xy[None], axis=-1), axis=1)
  np.testing.assert_allclose(nearest, half, atol=0.05)  # walls are WALL_OFFSET beyond both edges


def test_ground_texture_labels(scene):
  g, track = scene.ground, scene.track

  def label_at(xy):
    col = int((xy[0] - g.lo[0]) / g.texel)
    row = g.labels.shape[0] - 1 - int((xy[1] - g.lo[1]) / g.texel)
    return g.labels[row, col]

  i = len(track.s) // 3
  assert label_at(track.xy[i] + 0.25 * track.width * track.normal[i]) == scene_lib.ASPHALT
  assert label_at(track.xy[i] + (0.5 * track.width + 5.0) * track.normal[i]) == scene_lib.GRASS
  assert label_at(track.xy[i] - (0.5 * track.width + 5.0) * track.normal[i]) == scene_lib.GRASS
  assert label_at(track.xy[0] + np.array([0.3, 0.0])) == scene_lib.START_LINE
  assert g.rgb().shape == g.labels.shape + (3,) and g.rgb().dtype == np.uint8
  assert scene.full.ntex >= 1 and scene.full.tex_width.max() == g.labels.shape[1]
