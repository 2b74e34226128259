"""Tests for mjx_racer.sim.tires: the generalized forces agree with MuJoCo's own Jacobians, the
NumPy and JAX versions agree, MJX integrates them like MuJoCo, and the car obeys its friction
circle without oscillating."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_racer.sim import scene as scene_lib, tires
from mjx_racer.sim.track import load_track


@pytest.fixture(scope="module")
def model():
  return scene_lib.build_scene(load_track("tiny")).physics


def _moving_state(m, rng):
  """A random planar pose with speed, yaw rate, steering and wheel spins that slip."""
  d = mujoco.MjData(m)
  lay = tires.car_layout(m)
  d.qpos[lay.chassis_qpos] = [rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi)]
  d.qvel[lay.chassis_dofs] = [rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-1, 1)]
  d.qpos[lay.steer_qpos[:2]] = rng.uniform(-0.4, 0.4)
  d.qvel[lay.spin_dofs] = rng.uniform(-10, 70, 4)
  mujoco.mj_forward(m, d)
  return d


def test_generalized_forces_match_mujoco_jacobians(model):
  """qfrc equals the sum of mj_applyFT of each contact force at its contact point (no drag)."""
  params = tires.TireParams(drag=0.0)
  forces = tires.make_contact_forces(model, params, xp=np)
  qfrc_fn = tires.make_tire_forces(model, params, xp=np)
  rng = np.random.default_rng(0)
  for _ in range(10):
    d = _moving_state(model, rng)
    force, point = forces(d.qpos, d.qvel)
    ref = np.zeros(model.nv)
    for i, w in enumerate(tires.WHEELS):
      body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"wheel_{w}")
      mujoco.mj_applyFT(model, d, np.r_[force[i], 0.0], np.zeros(3), np.r_[point[i], 0.0], body, ref)
    np.testing.assert_allclose(qfrc_fn(d.qpos, d.qvel), ref, atol=1e-6 * np.abs(ref).max())
    # the contact point is the lowest point of each wheel
    centres = np.array([d.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"wheel_{w}")] for w in tires.WHEELS])
    np.testing.assert_allclose(point, centres[:, :2], atol=1e-9)
    np.testing.assert_allclose(centres[:, 2], scene_lib.WHEEL_RADIUS, atol=1e-9)


def test_numpy_and_jax_versions_agree(model):
  jax_fn = jax.jit(tires.make_tire_forces(model))
  np_fn = tires.make_tire_forces(model, xp=np)
  rng = np.random.default_rng(1)
  for _ in range(10):
    d = _moving_state(model, rng)
    ref = np_fn(d.qpos, d.qvel)
    got = np.asarray(jax_fn(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32)))
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=1e-3 * np.abs(ref).max())


def test_friction_circle_and_rest(model):
  """No tire pushes harder than mu * load; a car at rest or rolling straight feels no tire force."""
  params = tires.TireParams()
  forces = tires.make_contact_forces(model, params, xp=np)
  lay = tires.car_layout(model)
  rng = np.random.default_rng(2)
  for _ in range(50):
    d = _moving_state(model, rng)
    assert np.all(np.linalg.norm(forces(d.qpos, d.qvel)[0], axis=1) <= params.mu * lay.load + 1e-6)
  d = mujoco.MjData(model)
  np.testing.assert_array_equal(forces(d.qpos, d.qvel)[0], 0.0)
  d.qpos[lay.chassis_qpos[2]] = 0.7
  d.qvel[lay.chassis_dofs] = [15 * np.cos(0.7), 15 * np.sin(0.7), 0.0]
  d.qvel[lay.spin_dofs] = 15 / scene_lib.WHEEL_RADIUS
  np.testing.assert_allclose(forces(d.qpos, d.qvel)[0], 0.0, atol=1e-6)


def test_bad_params_raise(model):
  for kw in (dict(mu=0.0), dict(slip_scale=-1.0), dict(share_lat=0.0), dict(drag=-0.1)):
    with pytest.raises(ValueError):
      tires.make_tire_forces(model, tires.TireParams(**kw))


def _native_rollout(m, d, ctrl, steps):
  fn = tires.make_tire_forces(m, xp=np)
  for _ in range(steps):
    d.ctrl[:] = ctrl
    d.qfrc_applied[:] = fn(d.qpos, d.qvel)
    mujoco.mj_step(m, d)
  return d


def test_mjx_with_tire_forces_tracks_native_mujoco(model):
  """Forty physics steps (1 s) of a car braking into a turn: MJX (float32) follows MuJoCo."""
  rng = np.random.default_rng(3)
  d = _moving_state(model, rng)
  ctrl = np.array([0.3, 0.3, 0.0, 0.0, 0.4, 0.4, 0.4, 0.4])
  mx = mjx.put_model(model, impl="jax")
  fn = tires.make_tire_forces(model)

  def substep(dx, _):
    return mjx.step(mx, dx.replace(qfrc_applied=fn(dx.qpos, dx.qvel))), None

  dx = mjx.put_data(model, d).replace(ctrl=jnp.asarray(ctrl, jnp.float32))
  dx, _ = jax.jit(lambda x: jax.lax.scan(substep, x, None, length=40))(dx)
  ref = _native_rollout(model, d, ctrl, 40)
  np.testing.assert_allclose(np.asarray(dx.qpos), ref.qpos, atol=2e-3)
  np.testing.assert_allclose(np.asarray(dx.qvel), ref.qvel, atol=2e-2)


def test_low_speed_slip_decays_without_oscillating(model):
  """A sideways slide at walking pace dies out monotonically: the semi-implicit force is stable."""
  d = mujoco.MjData(model)
  lay = tires.car_layout(model)
  d.qvel[lay.chassis_dofs[1]] = 1.0  # sliding sideways at 1 m/s
  lateral = []
  fn = tires.make_tire_forces(model, xp=np)
  for _ in range(40):
    d.qfrc_applied[:] = fn(d.qpos, d.qvel)
    mujoco.mj_step(model, d)
    lateral.append(d.qvel[lay.chassis_dofs[1]])
  lateral = np.array(lateral)
  assert np.all(lateral > -1e-6) and np.all(np.diff(lateral) <= 1e-9) and lateral[-1] < 0.01


def test_full_brake_stops_within_friction_limits(model):
  """Locked wheels from 20 m/s: the car stops, no faster than mu * g allows, and not absurdly slowly."""
  params = tires.TireParams()
  d = mujoco.MjData(model)
  lay = tires.car_layout(model)
  d.qvel[lay.chassis_dofs[0]] = 20.0
  d.qvel[lay.spin_dofs] = 20.0 / scene_lib.WHEEL_RADIUS
  steps = 0
  fn = tires.make_tire_forces(model, xp=np)
  while d.qvel[lay.chassis_dofs[0]] > 0.1 and steps < 1000:
    d.ctrl[:] = [0, 0, 0, 0, 1, 1, 1, 1]
    d.qfrc_applied[:] = fn(d.qpos, d.qvel)
    mujoco.mj_step(model, d)
    steps += 1
  t = steps * model.opt.timestep
  assert 20.0 / (params.mu * tires.GRAVITY) - 0.1 <= t <= 3.0 * 20.0 / (params.mu * tires.GRAVITY), t
