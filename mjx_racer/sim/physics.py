"""The physics step: MJX's own pipeline, without the stages this car's model never uses.

`mjx.step` runs MuJoCo's generic pipeline: it also places cameras and lights,
looks for contacts, tendons, constraints and sensors, and factorizes the mass
matrix to solve for the explicit acceleration, which the implicitfast integrator
then throws away (it factorizes M - dt * dqfrc/dqvel itself). The racing car's
physics model has none of those (no contacts: the tire model of `tires.py`
supplies the ground's grip as `qfrc_applied`), so `make_step` composes the same
public MJX stages that matter, in mjx.step's order:

    kinematics, com_pos, crb, transmission  (position)
    fwd_velocity, fwd_actuation             (velocity, actuators)
    qfrc_smooth, implicit                   (integration)

qpos, qvel, act and time after a step equal mjx.step's (tests compare them);
qacc and qacc_smooth are not computed, and nothing reads them; xfrc_applied is
ignored (the car has no use for it). `make_step`
refuses a model that needs a skipped stage, so a change to the scene cannot
silently drop physics.
"""

from __future__ import annotations

from typing import Callable

import mujoco
from mujoco import mjx


def check_lean(m: mujoco.MjModel) -> None:
  """Raises ValueError when the model uses a stage the lean step skips."""
  disabled = m.opt.disableflags
  problems = []
  if m.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
    problems.append("the integrator is not implicitfast")
  if not disabled & mujoco.mjtDisableBit.mjDSBL_CONTACT and m.ngeom > 0:
    problems.append("contacts are enabled")
  if not disabled & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT and (m.neq or m.njnt):
    problems.append("constraints (limits, equalities, joint friction) are enabled")
  for count, name in (
    (m.ntendon, "tendons"),
    (m.nsensor, "sensors"),
    (m.neq, "equality constraints"),
    (m.nflex, "flexes"),
  ):
    if count:
      problems.append(f"the model has {name}")
  if problems:
    raise ValueError("the lean physics step cannot run this model: " + "; ".join(problems) + " (use mujoco.mjx.step)")


def make_step(m: mujoco.MjModel, mx: mjx.Model) -> Callable[[mjx.Data], mjx.Data]:
  """Returns step(data) -> data, one physics step of mx (built from m) with qfrc_applied as given."""
  check_lean(m)

  def step(d: mjx.Data) -> mjx.Data:
    d = mjx.kinematics(mx, d)
    d = mjx.com_pos(mx, d)
    d = mjx.crb(mx, d)
    d = mjx.transmission(mx, d)
    d = mjx.fwd_velocity(mx, d)
    d = mjx.fwd_actuation(mx, d)
    d = d.replace(qfrc_smooth=d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied)
    return mjx.implicit(mx, d)

  return step
