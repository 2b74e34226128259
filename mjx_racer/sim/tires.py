"""Tire forces for the planar car: the ground's grip, as generalized forces for MuJoCo.

The physics model has no contacts (see mjx_racer.sim.scene). Each physics step, the
four tires push on the car with a combined-slip friction model:

    slip   = (v_long - omega * R, v_lat) / max(|v_long|, |omega * R|, min_speed)
    force  = -mu * load * tanh(|slip| / slip_scale) * slip / |slip|

at each wheel's contact point, in the wheel's frame (its heading is the car's
yaw plus its steering angle). The slip is the contact point's velocity over the
ground, normalized like a slip ratio (longitudinal) and the tangent of a slip
angle (lateral), so grip saturates at mu * load inside a friction circle.
An explicit step of a stiff friction force oscillates at low speed, so the force
is taken semi-implicitly: with k = |force| / |slip| (the secant stiffness) and m
the effective mass of the car and wheel against that slip component,
force / (1 + k * dt / m) is the force at the end of the step for a linear tire.
It equals the explicit force when the tire is soft and cancels the slip in one
step when it is stiff (a rolling or locked wheel at low speed).
Aerodynamic drag acts at the centre of mass. The result is qfrc_applied.

`make_tire_forces(model, xp=jnp)` works with jax.numpy (inside the jitted env
step) and, with xp=numpy, for a native MuJoCo loop (the benchmark baseline and
the tests that compare MJX with MuJoCo).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_racer.sim import scene as scene_lib

WHEELS = ("fl", "fr", "rl", "rr")
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class TireParams:
  """Grip of the tires and the car's drag (static)."""

  mu: float = 1.2
  """Friction coefficient: the most a tire can push is mu * its load."""
  slip_scale: float = 0.08
  """Normalized slip at which a tire gives tanh(1) = 76% of its grip."""
  min_speed: float = 3.0
  """m/s: slips are normalized by at least this speed (below it they are velocities / min_speed)."""
  share_long: float = 1.0
  """Fraction of the effective mass a tire counts on against a longitudinal slip (its own wheel's spin)."""
  share_lat: float = 0.25
  """Same for a lateral slip: four tires push on one chassis, so each counts on a quarter."""
  drag: float = 0.4
  """Aerodynamic drag 0.5 * rho * Cd * A, N / (m/s)^2."""

  def validate(self) -> None:
    for name in ("mu", "slip_scale", "min_speed", "share_long", "share_lat"):
      if not getattr(self, name) > 0:
        raise ValueError(f"tire {name} must be > 0, got {getattr(self, name)}")
    if self.drag < 0:
      raise ValueError(f"tire drag must be >= 0, got {self.drag}")


@dataclasses.dataclass(frozen=True, eq=False)
class CarLayout:
  """Where the car's degrees of freedom and wheels are (static NumPy, from the MjModel)."""

  chassis_qpos: np.ndarray  # (3,) qpos addresses of x, y, yaw
  chassis_dofs: np.ndarray  # (3,) dof addresses of x, y, yaw
  steer_qpos: np.ndarray  # (4,) qpos address of each wheel's steering angle, -1 if not steered
  spin_dofs: np.ndarray  # (4,) dof address of each wheel's spin
  wheel_xy: np.ndarray  # (4, 2) wheel centres in the chassis frame, m
  load: np.ndarray  # (4,) static normal load on each tire, N
  mass_long: np.ndarray  # (4,) effective mass against a longitudinal slip (car and wheel spin), kg
  mass_lat: np.ndarray  # (4,) effective mass against a lateral slip, kg


def car_layout(model: mujoco.MjModel) -> CarLayout:
  """Reads the car's joints and masses from the physics model."""
  jnt = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
  chassis = [jnt(n) for n in ("car_x", "car_y", "car_yaw")]
  if min(chassis) < 0:
    raise ValueError("the physics model has no planar chassis (joints car_x, car_y, car_yaw)")
  steer = np.array([model.jnt_qposadr[jnt(f"steer_{w}")] if jnt(f"steer_{w}") >= 0 else -1 for w in WHEELS])
  spin = np.array([model.jnt_dofadr[jnt(f"spin_{w}")] for w in WHEELS])
  d = mujoco.MjData(model)
  mujoco.mj_forward(model, d)
  car = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "car")
  wheel_xy = np.array(
    [d.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"wheel_{w}")][:2] - d.xpos[car][:2] for w in WHEELS]
  )
  load = np.full(4, model.body_subtreemass[car] * GRAVITY / 4)
  full_m = np.zeros((model.nv, model.nv))
  mujoco.mj_fullM(model, d, full_m)
  m_inv = np.linalg.inv(full_m)
  dofs = np.array([model.jnt_dofadr[j] for j in chassis])

  def effective_mass(i, direction, spin_lever):  # 1 / (J M^-1 J^T) for a unit force at contact point i
    jac = np.zeros(model.nv)
    jac[dofs] = [direction[0], direction[1], wheel_xy[i, 0] * direction[1] - wheel_xy[i, 1] * direction[0]]
    jac[spin[i]] = spin_lever
    return 1.0 / (jac @ m_inv @ jac)

  radius = scene_lib.WHEEL_RADIUS
  mass_long = np.array([effective_mass(i, (1.0, 0.0), -radius) for i in range(4)])
  mass_lat = np.array([effective_mass(i, (0.0, 1.0), 0.0) for i in range(4)])
  qpos_adr = np.array([model.jnt_qposadr[j] for j in chassis])
  return CarLayout(qpos_adr, dofs, steer, spin, wheel_xy, load, mass_long, mass_lat)


def make_contact_forces(model: mujoco.MjModel, params: TireParams = TireParams(), xp=jnp) -> Callable:
  """Returns contact_forces(qpos, qvel) -> (force (4, 2), point (4, 2)) for one car (unbatched).

  force: each tire's push on the car in the world frame (x, y), N; point: where it acts,
  the contact point below each wheel centre (world x, y; z = 0). Wheels in WHEELS order.
  """
  tires = _make_tires(model, params, xp)

  def contact_forces(qpos, qvel):
    t = tires(qpos, qvel)
    return t["force"], xp.stack([t["x"] + t["rx"], t["y"] + t["ry"]], axis=-1)

  return contact_forces


def make_tire_forces(model: mujoco.MjModel, params: TireParams = TireParams(), xp=jnp) -> Callable:
  """Returns tire_forces(qpos, qvel) -> qfrc_applied (nv,) for one car (unbatched): the four
  contact forces of make_contact_forces and the aerodynamic drag, as generalized forces.

  Args:
    model: the physics MjModel (planar chassis; see mjx_racer.sim.scene).
    params: tire grip and drag.
    xp: jax.numpy (default, jittable) or numpy.
  """
  lay = car_layout(model)
  tires = _make_tires(model, params, xp, lay)
  nv, radius = model.nv, scene_lib.WHEEL_RADIUS

  def tire_forces(qpos, qvel):
    t = tires(qpos, qvel)
    force, rx, ry = t["force"], t["rx"], t["ry"]
    vx, vy = qvel[lay.chassis_dofs[0]], qvel[lay.chassis_dofs[1]]
    drag = params.drag * xp.sqrt(vx**2 + vy**2)
    chassis = xp.stack(
      [xp.sum(force[:, 0]) - drag * vx, xp.sum(force[:, 1]) - drag * vy, xp.sum(rx * force[:, 1] - ry * force[:, 0])]
    )
    qfrc = xp.zeros(nv, dtype=qvel.dtype)
    # a push f_long at the contact point, R below the wheel centre, is a torque -R f_long on the spin
    return _set(_set(qfrc, lay.chassis_dofs, chassis, xp), lay.spin_dofs, -radius * t["f_long"], xp)

  return tire_forces


def _make_tires(model: mujoco.MjModel, params: TireParams, xp, lay: CarLayout | None = None) -> Callable:
  """The tire model once: (qpos, qvel) -> dict of the chassis position x, y, the wheel offsets
  rx, ry (4,) in the world, each tire's longitudinal force f_long (4,) and its world force (4, 2)."""
  params.validate()
  lay = lay or car_layout(model)
  dt, radius = float(model.opt.timestep), scene_lib.WHEEL_RADIUS
  steered = lay.steer_qpos >= 0
  steer_adr = np.where(steered, lay.steer_qpos, 0)
  soft_long = dt / (params.share_long * lay.mass_long)  # s / kg
  soft_lat = dt / (params.share_lat * lay.mass_lat)
  grip = params.mu * lay.load

  def tires(qpos, qvel):
    x, y, yaw = qpos[lay.chassis_qpos[0]], qpos[lay.chassis_qpos[1]], qpos[lay.chassis_qpos[2]]
    vx, vy, wz = qvel[lay.chassis_dofs[0]], qvel[lay.chassis_dofs[1]], qvel[lay.chassis_dofs[2]]
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    rx = cy * lay.wheel_xy[:, 0] - sy * lay.wheel_xy[:, 1]  # wheel offsets in the world, (4,)
    ry = sy * lay.wheel_xy[:, 0] + cy * lay.wheel_xy[:, 1]
    wvx, wvy = vx - wz * ry, vy + wz * rx  # wheel centre velocities
    heading = yaw + xp.where(steered, qpos[steer_adr], 0.0)
    ch, sh = xp.cos(heading), xp.sin(heading)
    v_long, v_lat = ch * wvx + sh * wvy, -sh * wvx + ch * wvy
    roll = qvel[lay.spin_dofs] * radius
    slip_long, slip_lat = v_long - roll, v_lat  # contact point velocity over the ground
    scale = xp.maximum(xp.maximum(xp.abs(v_long), xp.abs(roll)), params.min_speed) * params.slip_scale
    slip = xp.sqrt(slip_long**2 + slip_lat**2)
    k = grip * _tanh_over_x(slip / scale, xp) / scale  # secant stiffness |force| / |slip|, N s/m
    f_long = -k * slip_long / (1.0 + k * soft_long)
    f_lat = -k * slip_lat / (1.0 + k * soft_lat)
    force = xp.stack([ch * f_long - sh * f_lat, sh * f_long + ch * f_lat], axis=-1)
    return dict(x=x, y=y, rx=rx, ry=ry, f_long=f_long, force=force)

  return tires


def _tanh_over_x(x, xp):
  """tanh(x) / x for x >= 0, finite at 0 (and its gradient too)."""
  small = x < 1e-3
  safe = xp.where(small, 1.0, x)
  return xp.where(small, 1.0 - x * x / 3.0, xp.tanh(safe) / safe)


def _set(x, index, values, xp):
  if xp is np:
    x = x.copy()
    x[index] = values
    return x
  return x.at[index].set(values)
