"""MuJoCo scenes for a track: a lean physics model (for MJX) and the full visual scene.

Two models share the car body tree, so a state of one is a state of the other:
- the physics model: the car alone, on a planar chassis (slide x, slide y, hinge
  yaw) with steered and spinning wheels. Nothing collides: the tire forces of
  mjx_racer.sim.tires act on the ground plane z = 0, and walls need no collision
  because leaving the track ends the episode (MJX on the CPU slows down with
  every geom and contact);
- the full scene: the ground with a baked track texture (geom group 0), wall
  boxes along both boundaries (group 1), the car (group 2), the `front` camera
  and the `lidar` site; lit by a pure ambient headlight so that what MuJoCo
  renders is exactly the flat texture and material colours our raycaster draws.

All of this is NumPy / host code that runs once per environment.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from mjx_racer.sim.track import Track

# Ground labels (texture classes) and their colours.
GRASS, ASPHALT, EDGE_LINE, CENTER_LINE, START_LINE = range(5)
PALETTE = np.array([[62, 128, 52], [92, 92, 98], [235, 235, 235], [225, 190, 40], [250, 250, 250]], np.uint8)
SKY_RGB = np.array([150, 190, 235], np.uint8)
WALL_RGB = np.array([205, 60, 50], np.uint8)

WALL_HEIGHT = 1.5  # m
WALL_THICKNESS = 0.3  # m
WALL_OFFSET = 2.0  # m beyond the track edge
WALL_TOLERANCE = 0.01  # m: walls follow the boundary to within 1 cm
GROUND_MARGIN = 60.0  # m of grass around the walls
EDGE_LINE_WIDTH = 0.4  # m
MAX_TEXTURE = 4096

WHEEL_RADIUS = 0.33
WHEEL_HALF_WIDTH = 0.12
WHEEL_MASS = 20.0  # kg each
WHEEL_ARMATURE = 4.0  # kg m^2: drivetrain and brake inertia added to each wheel's spin
WHEEL_X, WHEEL_Y, WHEEL_Z = 1.3, 0.8, -0.12
CHASSIS_MASS = 1200.0  # kg
CHASSIS_Z0 = WHEEL_RADIUS - WHEEL_Z  # chassis height: the wheels touch the ground (z = 0)
MAX_STEER = 0.45  # rad
CAMERA_POS = (2.35, 0.0, 0.45)  # in the chassis frame
CAMERA_PITCH = math.radians(8.0)  # looking down
CAMERA_FOVY = 70.0
LIDAR_POS = (2.3, 0.0, 0.1)


@dataclasses.dataclass(frozen=True, eq=False)
class Ground:
  """The baked ground texture as labels, and where it lies in the world (static)."""

  labels: np.ndarray  # (H, W) uint8, row 0 at the largest y
  lo: np.ndarray  # (2,) world x, y of the texture's min corner
  texel: float  # meters per texel

  @property
  def size(self) -> np.ndarray:
    """World extent (x, y) in meters."""
    return np.array([self.labels.shape[1], self.labels.shape[0]]) * self.texel

  def rgb(self) -> np.ndarray:
    return PALETTE[self.labels]


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
  """Everything static about a track's world.

  Attributes:
    physics: lean MjModel for MJX (the car alone).
    full: MjModel of the whole scene (ground texture, walls, car, camera, lidar site).
    walls: wall inner faces as 2-D segments (N, 2, 2), from, to.
    ground: the baked ground texture.
  """

  track: Track
  physics: mujoco.MjModel
  full: mujoco.MjModel
  walls: np.ndarray
  ground: Ground


def bake_ground(track: Track, max_size: int = MAX_TEXTURE, min_texel: float = 0.1) -> Ground:
  """Rasterises grass, asphalt, edge lines, center dashes and the start line."""
  lo, hi = track.bounds(WALL_OFFSET + WALL_THICKNESS + GROUND_MARGIN)
  texel = max(float((hi - lo).max()) / max_size, min_texel)
  w, h = (int(math.ceil(v / texel)) for v in hi - lo)
  img = Image.new("L", (w, h), GRASS)
  draw = ImageDraw.Draw(img)

  def px(p):  # world (..., 2) -> PIL pixel coordinates (x right, y down)
    return [((q[0] - lo[0]) / texel, (lo[1] + h * texel - q[1]) / texel) for q in np.atleast_2d(p)]

  left, right = track.boundary(1), track.boundary(-1)
  n = len(track.s)
  for i in range(n):
    j = (i + 1) % n
    draw.polygon(px([left[i], left[j], right[j], right[i]]), fill=ASPHALT)
  line_px = max(1, int(round(EDGE_LINE_WIDTH / texel)))
  for side in (1, -1):
    edge = track.boundary(side, -0.5 * EDGE_LINE_WIDTH - 0.3)
    draw.line(px(np.vstack([edge, edge[:1]])), fill=EDGE_LINE, width=line_px, joint="curve")
  dash = np.floor(track.s / 3.0) % 2 == 0
  for i in np.nonzero(dash)[0]:
    draw.line(px(track.xy[[i, (i + 1) % n]]), fill=CENTER_LINE, width=max(1, line_px // 2))
  t, nrm = track.xy[0], track.normal[0]
  fwd = np.array([nrm[1], -nrm[0]])
  half = 0.5 * track.width
  draw.polygon(px([t + nrm * half, t + nrm * half + fwd, t - nrm * half + fwd, t - nrm * half]), fill=START_LINE)
  return Ground(np.asarray(img, np.uint8), lo.astype(np.float64), texel)


def wall_sides(track: Track):
  """Inner faces of the (left, right) walls as segments (N, 2, 2), simplified to WALL_TOLERANCE."""
  sides = []
  for side in (1, -1):
    pts = track.boundary(side, WALL_OFFSET)
    idx = _simplify_closed(pts, WALL_TOLERANCE)
    loop = pts[np.append(idx, idx[0])]
    sides.append(np.stack([loop[:-1], loop[1:]], axis=1).astype(np.float64))
  return tuple(sides)


def _simplify_closed(pts: np.ndarray, tol: float) -> np.ndarray:
  """Greedy polyline simplification: indices of kept vertices of a closed polyline."""
  n = len(pts)
  keep, i = [0], 0
  while i < n:
    j = i + 2
    while j <= n:
      a, b = pts[i], pts[j % n]
      mid = pts[np.arange(i + 1, j) % n]
      ab = b - a
      dist = np.abs(ab[0] * (mid[:, 1] - a[1]) - ab[1] * (mid[:, 0] - a[0])) / max(np.linalg.norm(ab), 1e-9)
      if dist.max() > tol:
        break
      j += 1
    i = j - 1
    if i < n:
      keep.append(i)
  return np.array(keep)


def _car_xml() -> str:
  wheels = []
  for name, x, y, steer in (
    ("fl", WHEEL_X, WHEEL_Y, True),
    ("fr", WHEEL_X, -WHEEL_Y, True),
    ("rl", -WHEEL_X, WHEEL_Y, False),
    ("rr", -WHEEL_X, -WHEEL_Y, False),
  ):
    geom = (
      f'<geom name="wheel_{name}" type="cylinder" size="{WHEEL_RADIUS} {WHEEL_HALF_WIDTH}" '
      f'euler="{math.pi / 2} 0 0" mass="{WHEEL_MASS}" contype="0" conaffinity="0" group="2" '
      f'rgba="0.1 0.1 0.1 1"/>'
    )
    spin = f'<joint name="spin_{name}" type="hinge" axis="0 1 0" damping="0.5" armature="{WHEEL_ARMATURE}"/>'
    steer_joint = f'<joint name="steer_{name}" type="hinge" axis="0 0 1" damping="50" armature="1"/>' if steer else ""
    wheels.append(f'<body name="wheel_{name}" pos="{x} {y} {WHEEL_Z}">{steer_joint}{spin}{geom}</body>')
  cp, cy = math.sin(CAMERA_PITCH), math.cos(CAMERA_PITCH)
  return f"""
    <body name="car" pos="0 0 {CHASSIS_Z0}">
      <joint name="car_x" type="slide" axis="1 0 0"/>
      <joint name="car_y" type="slide" axis="0 1 0"/>
      <joint name="car_yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{CHASSIS_MASS}" diaginertia="350 1960 2260"/>
      <geom name="chassis" type="box" size="2.2 0.9 0.25" pos="0 0 0.25" contype="0" conaffinity="0" group="2" rgba="0.1 0.35 0.8 1"/>
      <geom name="cabin" type="box" size="1.0 0.75 0.3" pos="-0.4 0 0.75" contype="0" conaffinity="0" group="2" rgba="0.7 0.8 0.9 1"/>
      <site name="lidar" pos="{LIDAR_POS[0]} {LIDAR_POS[1]} {LIDAR_POS[2]}" size="0.05" group="2"/>
      <camera name="front" pos="{CAMERA_POS[0]} {CAMERA_POS[1]} {CAMERA_POS[2]}" xyaxes="0 -1 0 {cp:.6f} 0 {cy:.6f}" fovy="{CAMERA_FOVY}"/>
      <camera name="chase" pos="-11 0 4.5" xyaxes="0 -1 0 0.3 0 0.954" fovy="60"/>
      {"".join(wheels)}
    </body>"""


ACTUATORS = """
  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="2000" ctrlrange="-{s} {s}"/>
    <position name="steer_fr" joint="steer_fr" kp="2000" ctrlrange="-{s} {s}"/>
    <general name="motor_rl" joint="spin_rl" gaintype="affine" gainprm="800 0 -4" ctrlrange="0 1"/>
    <general name="motor_rr" joint="spin_rr" gaintype="affine" gainprm="800 0 -4" ctrlrange="0 1"/>
    <general name="brake_fl" joint="spin_fl" gaintype="affine" gainprm="0 0 -400" ctrlrange="0 1"/>
    <general name="brake_fr" joint="spin_fr" gaintype="affine" gainprm="0 0 -400" ctrlrange="0 1"/>
    <general name="brake_rl" joint="spin_rl" gaintype="affine" gainprm="0 0 -400" ctrlrange="0 1"/>
    <general name="brake_rr" joint="spin_rr" gaintype="affine" gainprm="0 0 -400" ctrlrange="0 1"/>
  </actuator>""".format(s=MAX_STEER)


def _option_xml(timestep: float) -> str:
  # No contacts and no constraints: the chassis is planar and the tire forces are ours (mjx_racer.sim.tires).
  return (
    f'<option timestep="{timestep}" integrator="implicitfast">'
    '<flag contact="disable" constraint="disable" eulerdamp="disable"/></option>'
  )


def physics_xml(track: Track, timestep: float) -> str:
  """MJCF of the lean physics model: the car alone (the ground acts through the tire forces)."""
  return f"""<mujoco model="{track.name}-physics">
  <compiler angle="radian"/>
  {_option_xml(timestep)}
  <worldbody>
    {_car_xml()}
  </worldbody>{ACTUATORS}
</mujoco>"""


def _wall_boxes(left: np.ndarray, right: np.ndarray) -> str:
  boxes = []
  for side, segs in ((1.0, left), (-1.0, right)):
    for a, b in segs:
      d = b - a
      length = float(np.linalg.norm(d))
      out = side * np.array([-d[1], d[0]]) / max(length, 1e-9)  # away from the track
      mid = 0.5 * (a + b) + out * 0.5 * WALL_THICKNESS
      boxes.append(
        f'<geom type="box" size="{0.5 * length:.4f} {0.5 * WALL_THICKNESS} {0.5 * WALL_HEIGHT}" '
        f'pos="{mid[0]:.4f} {mid[1]:.4f} {0.5 * WALL_HEIGHT}" euler="0 0 {math.atan2(d[1], d[0]):.6f}" '
        f'material="wall" contype="0" conaffinity="0" group="1"/>'
      )
  return "".join(boxes)


def scene_xml(track: Track, timestep: float, ground: Ground, left: np.ndarray, right: np.ndarray) -> str:
  """MJCF of the full scene (the texture data is attached afterwards via MjSpec)."""
  size = ground.size
  c = ground.lo + 0.5 * size
  extent = float(size.max())
  sky = " ".join(f"{v / 255:.4f}" for v in SKY_RGB)
  wall = " ".join(f"{v / 255:.4f}" for v in WALL_RGB)
  return f"""<mujoco model="{track.name}">
  <compiler angle="radian"/>
  {_option_xml(timestep)}
  <statistic extent="{extent:.1f}" center="{c[0]:.1f} {c[1]:.1f} 0"/>
  <visual>
    <headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/>
    <map znear="{0.05 / extent:.8f}" zfar="{40.0:.1f}" haze="0"/>
    <rgba haze="{sky} 1" fog="{sky} 1"/>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="{sky}" rgb2="{sky}" width="8" height="8"/>
    <material name="ground" texture="ground" texrepeat="1 1" texuniform="false" specular="0" shininess="0" reflectance="0"/>
    <material name="wall" rgba="{wall} 1" specular="0" shininess="0" reflectance="0"/>
  </asset>
  <worldbody>
    <geom name="ground" type="plane" pos="{c[0]:.4f} {c[1]:.4f} 0" size="{0.5 * size[0]:.4f} {0.5 * size[1]:.4f} 1" material="ground" contype="0" conaffinity="0" group="0"/>
    {_wall_boxes(left, right)}
    {_car_xml()}
  </worldbody>{ACTUATORS}
</mujoco>"""


def build_scene(track: Track, timestep: float = 0.025) -> Scene:
  """Builds both MuJoCo models and the static data the raycasters need."""
  ground = bake_ground(track)
  left, right = wall_sides(track)
  physics = mujoco.MjModel.from_xml_string(physics_xml(track, timestep))
  spec = mujoco.MjSpec.from_string(scene_xml(track, timestep, ground, left, right))
  h, w = ground.labels.shape
  tex = spec.add_texture(name="ground", type=mujoco.mjtTexture.mjTEXTURE_2D, width=w, height=h, nchannel=3)
  tex.data = np.ascontiguousarray(ground.rgb()).tobytes()  # row 0 at the largest y
  return Scene(track, physics, spec.compile(), np.concatenate([left, right]), ground)
