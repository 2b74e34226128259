"""Tests for mjx_racer.sim.physics: the lean step equals mjx.step on the car, and refuses models that
need a stage it skips."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_racer.sim import physics, scene as scene_lib, tires
from mjx_racer.sim.track import load_track


def test_lean_step_equals_mjx_step_on_the_car():
  """Sixty physics steps of a car braking into a turn with tire forces: qpos, qvel, act and time
  agree with mjx.step's (the same float32 operations, so to rounding)."""
  m = scene_lib.build_scene(load_track("tiny")).physics
  rng = np.random.default_rng(5)
  d = mujoco.MjData(m)
  lay = tires.car_layout(m)
  d.qpos[lay.chassis_qpos] = [3.0, -2.0, 0.7]
  d.qvel[lay.chassis_dofs] = [12.0, 3.0, 0.4]
  d.qvel[lay.spin_dofs] = rng.uniform(10, 40, 4)
  d.ctrl[:] = [0.3, 0.3, 0.6, 0.6, 0.2, 0.2, 0.2, 0.2]
  mujoco.mj_forward(m, d)
  mx = mjx.put_model(m, impl="jax")
  forces = tires.make_tire_forces(m)
  lean = physics.make_step(m, mx)

  def run(step):
    def substep(dx, _):
      return step(dx.replace(qfrc_applied=forces(dx.qpos, dx.qvel))), None

    return jax.jit(lambda x: jax.lax.scan(substep, x, None, length=60)[0])(mjx.put_data(m, d, impl="jax"))

  ref, got = run(lambda x: mjx.step(mx, x)), run(lean)
  assert float(jnp.max(jnp.abs(ref.qvel - jnp.asarray(d.qvel, jnp.float32)))) > 1.0  # the state did move
  for field in ("qpos", "qvel", "act", "time"):
    np.testing.assert_allclose(
      np.asarray(getattr(got, field)), np.asarray(getattr(ref, field)), rtol=1e-5, atol=1e-5, err_msg=field
    )


def test_lean_step_reads_only_the_state_not_the_derived_fields():
  """env.reset leaves out mjx.forward: a step must not read fields the previous forward pass left.
  From mjx.make_data's zeros or from mj_forward's values, the same step gives the same state."""
  m = scene_lib.build_scene(load_track("tiny")).physics
  lay = tires.car_layout(m)
  d = mujoco.MjData(m)
  d.qpos[lay.chassis_qpos] = [3.0, -2.0, 0.7]
  d.qvel[lay.chassis_dofs] = [12.0, 3.0, 0.4]
  d.ctrl[:] = [0.3, 0.3, 0.6, 0.6, 0.2, 0.2, 0.2, 0.2]
  mujoco.mj_forward(m, d)
  mx = mjx.put_model(m, impl="jax")
  forces, lean = tires.make_tire_forces(m), physics.make_step(m, mx)
  step = jax.jit(lambda x: lean(x.replace(qfrc_applied=forces(x.qpos, x.qvel))))
  forwarded = mjx.put_data(m, d, impl="jax")
  bare = mjx.make_data(mx).replace(qpos=forwarded.qpos, qvel=forwarded.qvel, ctrl=forwarded.ctrl)
  assert float(jnp.max(jnp.abs(forwarded.xpos - bare.xpos))) > 1.0  # the derived fields differ
  for field in ("qpos", "qvel", "act", "time"):
    np.testing.assert_array_equal(
      np.asarray(getattr(step(bare), field)), np.asarray(getattr(step(forwarded), field)), err_msg=field
    )


@pytest.mark.parametrize(
  "xml, reason",
  [
    (
      '<mujoco><worldbody><geom type="plane" size="1 1 .1"/><body><freejoint/><geom size=".1"/></body>'
      "</worldbody></mujoco>",
      "integrator",
    ),
    (
      '<mujoco><option integrator="implicitfast"/><worldbody><geom type="plane" size="1 1 .1"/><body>'
      '<freejoint/><geom size=".1"/></body></worldbody></mujoco>',
      "contacts",
    ),
    (
      '<mujoco><option integrator="implicitfast"><flag contact="disable" constraint="disable"/></option>'
      '<worldbody><body><joint name="j" type="hinge"/><geom size=".1"/></body></worldbody>'
      '<sensor><jointpos joint="j"/></sensor></mujoco>',
      "sensors",
    ),
  ],
)
def test_lean_step_refuses_models_that_need_a_skipped_stage(xml, reason):
  m = mujoco.MjModel.from_xml_string(xml)
  with pytest.raises(ValueError, match=reason):
    physics.make_step(m, mjx.put_model(m, impl="jax"))


def test_lean_step_accepts_the_shipped_scenes():
  for name in ("tiny", "training"):
    physics.check_lean(scene_lib.build_scene(load_track(name)).physics)
