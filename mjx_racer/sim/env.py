"""The racing environment: an MJX car on a track with the paper's three sensors, as a brax Env.

    state = env.reset(key)           # brax State; obs is a dict keyed by sensor
    state = env.step(state, action)  # action [steer, accel] in [-1, 1]^2

Each control step runs `substeps` MJX physics steps (env.dt = substeps * timestep;
mjx_racer.sim.physics: MJX's pipeline without the stages the car never uses)
of a planar car pushed by the tire forces of mjx_racer.sim.tires, then the selected sensors from the new pose, the reward of the paper's
supplementary (Lau's TORCS reward with the side-drift penalty) and the
termination tests. Everything the episode needs lives in `pipeline_state` (a
RacerState), so brax's AutoResetWrapper resets it whole.
"""

from __future__ import annotations

import collections
import dataclasses
import json
from typing import Callable, Dict, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from mjx_racer.sim import physics, raycast, scene as scene_lib, spec, tires
from mjx_racer.sim.env_config import EnvConfig
from mjx_racer.sim.spec import SENSORS, STACK, EnvConfigError
from mjx_racer.sim.track import Track, load_track, make_projector, wrap_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RacerState:
  """Everything that changes during an episode (brax's pipeline_state).

  Code that moves the car by hand (editing data.qpos) must also set `track_index`
  (e.g. from `make_projector(track)(xy)[3]`): the next step searches the centerline
  only near it, and the sensors' wall culling depends on the resulting arc length.
  """

  data: mjx.Data
  laser_ring: jax.Array  # (4, 19) float32, row 0 newest; (0,) if laser is off
  camera_ring: jax.Array  # (4, H, W, 3) uint8, index 0 newest; (0,) if camera is off
  physical: jax.Array  # (10,) the physical sensor at this step
  s: jax.Array  # arc length of the car on the centerline, m
  track_index: jax.Array  # nearest centerline sample, int32 (search hint for the next step)
  progress: jax.Array  # signed distance driven along the centerline since reset, m
  laps: jax.Array  # completed laps, int32
  lap_start: jax.Array  # sim time the current lap started, s
  last_lap_time: jax.Array  # duration of the last completed lap, s (0 before)
  steps: jax.Array  # control steps since reset, int32
  stalled: jax.Array  # consecutive stalled control steps, int32
  bad_actions: jax.Array  # non-finite actions replaced by 0 this episode, int32
  direction: jax.Array  # +1 the circuit's own direction, -1 backwards (EnvConfig.reverse_prob), float32


class RacerEnv(Env):
  """A car on a track with physical / laser / camera sensors (brax Env)."""

  def __init__(self, track, sensors: Sequence[str] = SENSORS, config: Optional[EnvConfig] = None, **options):
    config = dataclasses.replace(config or EnvConfig(), **options)
    config.validate()
    self.config = config
    self.sensors = spec.canonical_sensors(sensors)
    self.track: Track = load_track(track)
    parts = _static_parts(self.track, self.sensors, config)
    self.scene = parts.scene
    self._model, self._physics_step, self._project = parts.model, parts.physics_step, parts.project
    self._ids, self._tire_forces = parts.ids, parts.tire_forces
    self._lidar, self._camera = parts.lidar, parts.camera

  # --- brax Env interface -------------------------------------------------
  @property
  def dt(self) -> float:
    return self.config.timestep * self.config.substeps

  @property
  def observation_size(self) -> Dict[str, Tuple[int, ...]]:
    specs = spec.observation_specs(self.sensors, self.config.image_size)
    return {k: shape for k, (shape, _) in specs.items()}

  @property
  def action_size(self) -> int:
    return spec.ACTION_SIZE

  @property
  def backend(self) -> str:
    return "mjx"

  @property
  def lidar_range(self) -> float:
    return self.config.lidar_range

  def reset(self, rng: jax.Array) -> State:
    direction, key_start = self._direction(rng)
    qpos, qvel = self._start_state(key_start, direction)
    # No mjx.forward: a physics step recomputes every derived field from qpos and qvel, and
    # nothing reads them in between (to_mujoco runs mj_forward). Leaving it out keeps an
    # autoreset branch's tracing and compilation small.
    data = mjx.make_data(self._model).replace(qpos=qpos, qvel=qvel)
    s, lateral, tangent, index = self._project(qpos[:2])
    laser_ring, camera_ring = self._start_rings(qpos, qvel, s)
    zero_f, zero_i = jnp.zeros(()), jnp.zeros((), jnp.int32)
    rstate = RacerState(
      data=data,
      physical=self._physical(qpos, qvel, lateral, tangent, direction),
      track_index=index,
      laser_ring=laser_ring if laser_ring is not None else jnp.zeros((0,)),
      camera_ring=camera_ring if camera_ring is not None else jnp.zeros((0,), jnp.uint8),
      s=s,
      progress=zero_f,
      laps=zero_i,
      lap_start=zero_f,
      last_lap_time=zero_f,
      steps=zero_i,
      stalled=zero_i,
      bad_actions=zero_i,
      direction=direction,
    )
    obs = self._observe(rstate)
    metrics = {k: zero_f for k in _METRIC_NAMES}
    info = {"truncation": zero_f, "termination": zero_f}
    return State(rstate, obs, zero_f, zero_f, metrics, info)

  def step(self, state: State, action: jax.Array) -> State:
    rs: RacerState = state.pipeline_state
    action = jnp.asarray(action, jnp.float32)  # a weak-typed action would retrace the next step
    finite = jnp.isfinite(action)
    action = jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0)
    data = self._physics(rs.data, action)
    nonfinite = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
    # an unstable step ends the episode; sense from the last finite pose so obs and metrics stay finite
    finite_or_zero = lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    qpos = finite_or_zero(jnp.where(nonfinite, rs.data.qpos, data.qpos))
    qvel = finite_or_zero(jnp.where(nonfinite, rs.data.qvel, data.qvel))
    s, lateral, tangent, index = self._project(qpos[:2], rs.track_index)
    laser, frame = self._sense(qpos, s)
    physical = self._physical(qpos, qvel, lateral, tangent, rs.direction)
    rs = self._advance(rs, data, s, laser, frame, bad=jnp.sum(~finite) > 0, speed=physical[0])
    rs = dataclasses.replace(rs, physical=physical, track_index=index)
    v, track_pos, theta = physical[:3], physical[3], physical[4]
    reward_terms = {
      "progress": v[0] * jnp.cos(theta),
      "side_drift": -jnp.abs(v[0] * jnp.sin(theta)),
      "off_center": -v[0] * jnp.abs(track_pos),
    }
    reward = sum(reward_terms.values())
    off_track = jnp.abs(track_pos) > 1.0
    backwards = jnp.cos(theta) < self.config.backward_cos
    stall = rs.stalled >= self.config.stall_steps
    truncated = rs.steps >= self.config.max_steps
    terminated = off_track | backwards | stall | nonfinite
    done = terminated | truncated
    reward = jnp.where(nonfinite, 0.0, reward)
    metrics = dict(state.metrics)  # wrappers may keep their own entries here
    metrics.update({f"reward/{k}": jnp.where(nonfinite, 0.0, x) for k, x in reward_terms.items()})
    metrics.update(
      progress=rs.progress,
      laps=rs.laps.astype(jnp.float32),
      lap_time=rs.last_lap_time,
      speed=v[0],
      track_pos=track_pos,
      bad_actions=rs.bad_actions.astype(jnp.float32),
      nonfinite=nonfinite.astype(jnp.float32),
      off_track=off_track.astype(jnp.float32),
      backwards=backwards.astype(jnp.float32),
      stalled=stall.astype(jnp.float32),
    )
    info = dict(
      state.info, truncation=(truncated & ~terminated).astype(jnp.float32), termination=terminated.astype(jnp.float32)
    )
    return state.replace(
      pipeline_state=rs,
      obs=self._observe(rs),
      reward=reward.astype(jnp.float32),
      done=done.astype(jnp.float32),
      metrics=metrics,
      info=info,
    )

  # --- pieces -------------------------------------------------------------
  def _direction(self, rng) -> Tuple[jax.Array, jax.Array]:
    """(direction, key of the start): +1 (the circuit's own direction) or -1 (backwards, with
    probability reverse_prob). Without a draw (reverse_prob 0 or 1) the start's key is the one it
    always was, so seeded starts stay where they were."""
    p = self.config.reverse_prob
    if p <= 0.0 or p >= 1.0:
      (key_start,) = jax.random.split(rng, 1)
      return jnp.float32(-1.0 if p >= 1.0 else 1.0), key_start
    key_start, key_direction = jax.random.split(rng)
    return jnp.where(jax.random.bernoulli(key_direction, p), -1.0, 1.0).astype(jnp.float32), key_start

  def _start_state(self, key, direction):
    tr = self.track
    lo, hi = self.config.start_speed, self.config.start_speed_max
    if hi > lo:
      key, key_speed = jax.random.split(key)
      v = jax.random.uniform(key_speed, (), jnp.float32, lo, hi)
    else:
      v = lo
    if self.config.random_start:
      i = jax.random.randint(key, (), 0, len(tr.xy))
      xy, yaw = jnp.asarray(tr.xy, jnp.float32)[i], jnp.asarray(tr.heading, jnp.float32)[i]
    else:
      p, h = tr.start_pose
      xy, yaw = jnp.asarray(p, jnp.float32), jnp.float32(h)
    yaw = jnp.where(direction < 0, wrap_angle(yaw + jnp.pi), yaw)
    qpos = jnp.asarray(self.scene.physics.qpos0, jnp.float32).at[:3].set(jnp.stack([xy[0], xy[1], yaw]))
    qvel = jnp.zeros(self.scene.physics.nv, jnp.float32)
    qvel = qvel.at[:2].set(v * jnp.array([jnp.cos(yaw), jnp.sin(yaw)]))
    qvel = qvel.at[jnp.asarray(self._ids["spin_dofs"])].set(v / scene_lib.WHEEL_RADIUS)
    return qpos, qvel

  def _start_rings(self, qpos, qvel, s):
    """(laser ring, camera ring) of a reset, row 0 newest; None for a sensor that is off.

    With start_history and a start speed that can be above 0, row k is sensed at the pose
    k control steps back along the start velocity (same heading); else every row is the
    first frame.
    """
    if self._lidar is None and self._camera is None:
      return None, None
    moving = max(self.config.start_speed, self.config.start_speed_max) > 0
    if not (self.config.start_history and moving):  # static: a standing start needs one frame
      laser, frame = self._sense(qpos, s)
      ring = lambda x: None if x is None else jnp.repeat(x[None], STACK, 0)
      return ring(laser), ring(frame)
    back = jnp.arange(STACK, dtype=jnp.float32)[:, None] * self.dt  # (STACK, 1) seconds ago
    poses = jnp.repeat(qpos[None], STACK, 0).at[:, :2].add(-back * qvel[None, :2])
    arcs = jax.vmap(lambda xy: self._project(xy)[0])(poses[:, :2]).at[0].set(s)
    return jax.vmap(self._sense)(poses, arcs)

  def _physics(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
    steer, accel = action[0], action[1]
    ctrl = jnp.concatenate(
      [
        jnp.full(2, steer * scene_lib.MAX_STEER),
        jnp.full(2, jnp.maximum(accel, 0.0)),
        jnp.full(4, jnp.maximum(-accel, 0.0)),
      ]
    )
    data = data.replace(ctrl=ctrl)

    def physics_substep(d, _):
      d = d.replace(qfrc_applied=self._tire_forces(d.qpos, d.qvel))
      return self._physics_step(d), None

    data, _ = jax.lax.scan(physics_substep, data, None, length=self.config.substeps)
    return data

  def _sense(self, qpos, s):
    laser = frame = None
    if self._lidar is not None:
      rot = _yaw_to_mat(qpos[2])
      position = jnp.stack([qpos[0], qpos[1], jnp.float32(scene_lib.CHASSIS_Z0)])
      site_rot = rot @ self._ids["lidar_rot"]
      origin = position + rot @ self._ids["lidar_pos"]
      laser = self._lidar(origin, site_rot, s, jnp.arctan2(site_rot[1, 0], site_rot[0, 0]))
    if self._camera is not None:
      frame = self._camera(qpos[:2], qpos[2], s)
    return laser, frame

  def _advance(self, rs: RacerState, data, s, laser, frame, bad, speed) -> RacerState:
    length = self.track.length
    ds = jnp.mod(s - rs.s + 0.5 * length, length) - 0.5 * length
    progress = rs.progress + rs.direction * ds
    time = (rs.steps + 1) * self.dt
    laps = jnp.maximum(rs.laps, jnp.floor(progress / length).astype(jnp.int32))
    new_lap = laps > rs.laps
    grace = rs.steps >= self.config.stall_steps
    stalled = jnp.where(grace & (speed < self.config.stall_speed), rs.stalled + 1, 0)
    return dataclasses.replace(
      rs,
      data=data,
      s=s,
      progress=progress,
      laps=laps,
      laser_ring=_push(rs.laser_ring, laser),
      camera_ring=_push(rs.camera_ring, frame),
      lap_start=jnp.where(new_lap, time, rs.lap_start),
      last_lap_time=jnp.where(new_lap, time - rs.lap_start, rs.last_lap_time),
      steps=rs.steps + 1,
      stalled=stalled,
      bad_actions=rs.bad_actions + bad.astype(jnp.int32),
    )

  def _observe(self, rs: RacerState) -> Dict[str, jax.Array]:
    obs = {}
    if "physical" in self.sensors:
      obs["physical"] = rs.physical
    if "laser" in self.sensors:
      obs["laser"] = rs.laser_ring
    if "camera" in self.sensors:
      obs["camera"] = rs.camera_ring
    return obs

  def _physical(self, qpos, qvel, lateral, tangent, direction) -> jax.Array:
    """[car-frame velocity (3), trackPos, heading error, 4 wheel spins, motor speed] (10,);
    trackPos and heading error against the centerline driven in `direction` (+1 or -1)."""
    v = _yaw_to_mat(qpos[2]).T @ jnp.stack([qvel[0], qvel[1], jnp.zeros_like(qvel[0])])
    lateral = direction * lateral  # the left normal of the reversed centerline is the right one
    theta = wrap_angle(qpos[2] - jnp.where(direction < 0, tangent + jnp.pi, tangent))
    spins = qvel[jnp.asarray(self._ids["spin_dofs"])]
    motor = jnp.mean(spins[2:])
    vec = jnp.concatenate([v, jnp.stack([lateral / (0.5 * self.track.width), theta]), spins, motor[None]])
    return vec.astype(jnp.float32)

  # --- host side ----------------------------------------------------------
  def to_mujoco(self, state) -> Tuple[mujoco.MjModel, mujoco.MjData]:
    """The full scene (walls, texture, camera) at one unbatched state's pose, after mj_forward."""
    rs = state.pipeline_state if isinstance(state, State) else state
    qpos = np.asarray(rs.data.qpos, np.float64)
    if qpos.ndim != 1:
      raise ValueError(f"to_mujoco takes one unbatched state; got qpos of shape {qpos.shape}")
    m = self.scene.full
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.qvel[:] = np.asarray(rs.data.qvel, np.float64)
    d.ctrl[:] = np.asarray(rs.data.ctrl, np.float64)
    mujoco.mj_forward(m, d)
    return m, d


_METRIC_NAMES = (
  "reward/progress",
  "reward/side_drift",
  "reward/off_center",
  "progress",
  "laps",
  "lap_time",
  "speed",
  "track_pos",
  "bad_actions",
  "nonfinite",
  "off_track",
  "backwards",
  "stalled",
)


@dataclasses.dataclass(frozen=True, eq=False)
class _StaticParts:
  """What an env builds once from its track and sensor geometry (NumPy tables, the MuJoCo models,
  the jitted pieces' closures); nothing in it changes after it is built."""

  scene: scene_lib.Scene
  model: mjx.Model
  physics_step: Callable
  project: Callable
  ids: dict
  tire_forces: Callable
  lidar: Optional[Callable]
  camera: Optional[Callable]


_STATIC_CACHE: collections.OrderedDict = collections.OrderedDict()  # key -> _StaticParts, oldest first
_STATIC_CACHE_SIZE = 8


def _static_parts(track: Track, sensors: tuple, config: EnvConfig) -> _StaticParts:
  """The static parts of an env of `track`, `sensors` and config's geometry, shared by every env
  built with the same ones in this process (a run builds its training and evaluation envs of one
  track, which differ only in per-episode options: the culling tables, the baked ground and the
  MJX model take seconds to build)."""
  # this process's first device: under jax.distributed, jax.devices()[0] may be on another host
  device = jax.local_devices()[0]
  key = (
    json.dumps(track.to_json(), sort_keys=True),  # a track's name, width and points build all of it
    config.timestep,
    "laser" in sensors and config.lidar_range,
    "camera" in sensors and config.image_size,
    device,
  )
  parts = _STATIC_CACHE.get(key)
  if parts is None:
    parts = _build_static_parts(track, sensors, config, device)
    _STATIC_CACHE[key] = parts
    while len(_STATIC_CACHE) > _STATIC_CACHE_SIZE:
      _STATIC_CACHE.popitem(last=False)
  _STATIC_CACHE.move_to_end(key)
  return parts


def _build_static_parts(track: Track, sensors: tuple, config: EnvConfig, device) -> _StaticParts:
  scene = scene_lib.build_scene(track, config.timestep)
  model = mjx.put_model(scene.physics, device=device, impl="jax")
  ids = _model_ids(scene.physics)
  lidar = raycast.make_lidar(scene, spec.LASER_BEAMS, config.lidar_range) if "laser" in sensors else None
  camera = (
    raycast.make_camera(
      scene, np.asarray(ids["cam_pos"]), np.asarray(ids["cam_rot"]), config.image_size, config.image_size
    )
    if "camera" in sensors
    else None
  )
  return _StaticParts(
    scene=scene,
    model=model,
    physics_step=physics.make_step(scene.physics, model),
    project=make_projector(track),
    ids=ids,
    tire_forces=tires.make_tire_forces(scene.physics),
    lidar=lidar,
    camera=camera,
  )


def _push(ring, new):
  if new is None:
    return ring
  return jnp.concatenate([new[None].astype(ring.dtype), ring[:-1]], axis=0)


def _model_ids(m: mujoco.MjModel) -> dict:
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  spin = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"spin_{w}")] for w in ("fl", "fr", "rl", "rr")]
  car = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")
  body_rot = d.xmat[car].reshape(3, 3)

  def local(pos, mat):
    return body_rot.T @ (pos - d.xpos[car]), body_rot.T @ mat.reshape(3, 3)

  site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "lidar")
  lidar_pos, lidar_rot = local(d.site_xpos[site], d.site_xmat[site])
  cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front")
  cam_pos, cam_rot = local(d.cam_xpos[cam], d.cam_xmat[cam])
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  return {
    "spin_dofs": np.array(spin),
    "lidar_pos": f32(lidar_pos),
    "lidar_rot": f32(lidar_rot),
    "cam_pos": f32(cam_pos),
    "cam_rot": f32(cam_rot),
  }


def _yaw_to_mat(yaw):
  """The chassis rotation (3, 3) for a yaw angle (the chassis is planar)."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  zero, one = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.array([[c, -s, zero], [s, c, zero], [zero, zero, one]])


def make_env(track, sensors: Sequence[str] = SENSORS, **options) -> RacerEnv:
  """Builds the racing environment.

  Args:
    track: a shipped track name, a path to a track JSON file, a dict or a Track.
    sensors: any non-empty subset of ("physical", "laser", "camera").
    **options: fields of EnvConfig (timestep, substeps, max_steps, lidar_range, ...).
  Returns:
    A brax Env whose observations are dicts keyed by sensor name.
  """
  unknown = [k for k in options if k not in {f.name for f in dataclasses.fields(EnvConfig)}]
  if unknown:
    allowed = ", ".join(f.name for f in dataclasses.fields(EnvConfig))
    raise EnvConfigError(f"unknown env option {unknown[0]!r}; allowed: {allowed}")
  return RacerEnv(track, sensors, **options)
