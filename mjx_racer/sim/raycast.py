"""Raycasters specialised to the static track scene: the lidar and the front camera.

Only the car moves, so everything about the world is static and prepared once in
NumPy: the wall faces as 2-D segments (walls are vertical boxes of height
WALL_HEIGHT), the baked ground texture, and culling tables that list, for each
stretch of the track and each heading sector, the few wall segments a sensor
there can see. Per step the sensors gather those K segments and intersect rays
with them in closed form; no per-geom loop, no BVH.

- Lidar: rays in the `lidar` site's x-y plane, intersected exactly with the
  vertical wall faces (the same faces mujoco.mj_ray hits on the full scene).
- Camera: a pinhole with MuJoCo's conventions (looks along -z, y up), rigidly
  mounted on the planar chassis. Walls are vertical, so a 1-D table of inverse
  wall depth over the horizontal image coordinate u = lateral/forward, cast once
  per frame, gives every pixel's wall hit by linear interpolation (exact along a
  planar wall); the ground is the plane z=0 with the texture looked up at the hit
  point; everything else is sky. The chassis only moves in x, y and yaw, so each
  pixel's u, its wall-height bounds and its ground hit in the body frame are
  static, prepared in NumPy once.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax.numpy as jnp
import numpy as np

from mjx_racer.sim import scene as scene_lib
from mjx_racer.sim.track import Track, wrap_angle

N_SECTORS = 16
BIN_LENGTH = 5.0  # m of centerline per culling bin


@dataclasses.dataclass(frozen=True, eq=False)
class Culling:
  """Static culling table: candidates[bin, sector] lists wall segment ids (padded)."""

  candidates: np.ndarray  # (n_bins, N_SECTORS, K) int32; id len(walls) = dummy
  bin_length: float

  @property
  def k(self) -> int:
    return self.candidates.shape[-1]


def build_culling(
  track: Track,
  walls: np.ndarray,
  half_fov: float,
  max_range: float,
  origin_offset: float,
  bin_length: float = BIN_LENGTH,
) -> Culling:
  """Lists, per (bin, sector), every wall segment a sensor there could see.

  A sensor is anywhere within `origin_offset` m of an on-track point of the bin,
  looking within `half_fov` of the sector's heading, up to `max_range` m. The
  test is conservative (points along each segment, with angular slack for the
  size of the region), so no visible segment is ever culled.
  """
  n_bins = max(1, int(math.ceil(track.length / bin_length)))
  centers = np.array([_at_arc(track, (b + 0.5) * bin_length) for b in range(n_bins)])
  rho = math.hypot(0.5 * bin_length, 0.5 * track.width) + origin_offset + 1.0
  pts, ids = _sample_segments(walls, 1.0)
  sectors = 2 * np.pi * np.arange(N_SECTORS) / N_SECTORS
  delta = np.pi / N_SECTORS + half_fov
  table = []
  for c in centers:
    v = pts - c
    dist = np.hypot(v[:, 0], v[:, 1])
    near = np.flatnonzero(dist <= max_range + rho)  # the only points a sensor here can see
    v, dist = v[near], dist[near]
    slack = np.arcsin(np.clip((rho + 0.5) / np.maximum(dist, 1e-9), 0.0, 1.0))
    ang = np.arctan2(v[:, 1], v[:, 0])
    diff = np.abs(wrap_angle(ang[None, :] - sectors[:, None]))
    seen = (diff <= delta + slack[None, :]) | (dist[None, :] <= rho + 0.5)
    table.append([np.unique(ids[near[row]]) for row in seen])
  k = max(1, max(len(x) for row in table for x in row))
  out = np.full((n_bins, N_SECTORS, k), len(walls), np.int32)
  for b, row in enumerate(table):
    for j, x in enumerate(row):
      out[b, j, : len(x)] = x
  return Culling(out, float(bin_length))


def _at_arc(track: Track, s: float) -> np.ndarray:
  i = int(s / track.ds) % len(track.xy)
  return track.xy[i]


def _sample_segments(walls: np.ndarray, step: float):
  pts, ids = [], []
  for i, (a, b) in enumerate(walls):
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    pts.append(a + t * (b - a))
    ids.append(np.full(n + 1, i))
  return np.concatenate(pts), np.concatenate(ids)


def _padded_walls(walls: np.ndarray) -> jnp.ndarray:
  dummy = np.full((1, 2, 2), 1e7)  # zero-length, never hit
  return jnp.asarray(np.concatenate([walls, dummy]), jnp.float32)


def _candidates(culling: Culling, walls_j, s, yaw):
  table = jnp.asarray(culling.candidates)
  b = jnp.clip((s / culling.bin_length).astype(jnp.int32), 0, table.shape[0] - 1)
  k = jnp.mod(jnp.round(yaw / (2 * np.pi / N_SECTORS)).astype(jnp.int32), N_SECTORS)
  return walls_j[table[b, k]]  # (K, 2, 2)


def _ray_segments(o_xy, d_xy, segs):
  """Distance along 2-D rays to segments: o (2,), d (R, 2), segs (K,2,2) -> t (R, K), inf if missed."""
  a, e = segs[:, 0], segs[:, 1] - segs[:, 0]  # (K, 2)
  w = a - o_xy  # (K, 2)
  w_x_e = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]  # (K,) per segment, not per pair
  den = d_xy[:, None, 0] * e[None, :, 1] - d_xy[:, None, 1] * e[None, :, 0]  # (R, K)
  inv = 1.0 / jnp.where(jnp.abs(den) > 1e-9, den, jnp.inf)
  t = w_x_e[None, :] * inv
  u = (w[None, :, 0] * d_xy[:, None, 1] - w[None, :, 1] * d_xy[:, None, 0]) * inv
  ok = (t > 0.0) & (u >= 0.0) & (u <= 1.0)
  return jnp.where(ok, t, jnp.inf)


def _wall_inverse_depth(origin_xy, fwd, lat, segs, bins, near: float = 0.05):
  """Nearest-wall inverse depth 1/f for 2-D rays along fwd + u * lat, u in bins (n,).

  Each segment is taken into the (forward, lateral) frame, clipped to f >= near,
  and projected to an interval of u over which its inverse depth is affine in u;
  the table is the per-bin maximum over segments (0 where no wall).
  """
  rel = segs - origin_xy  # (K, 2, 2)
  f = rel @ fwd  # (K, 2)
  l = rel @ lat
  fa, fb, la, lb = f[:, 0], f[:, 1], l[:, 0], l[:, 1]
  visible = (fa >= near) | (fb >= near)
  t = (near - fa) / jnp.where(jnp.abs(fb - fa) > 1e-9, fb - fa, 1e-9)
  clip_a, clip_b = fa < near, fb < near
  la = jnp.where(clip_a, la + t * (lb - la), la)
  lb = jnp.where(clip_b, la + t * (lb - la), lb)
  fa, fb = jnp.maximum(fa, near), jnp.maximum(fb, near)
  ua, ub = la / fa, lb / fb
  ia, ib = 1.0 / fa, 1.0 / fb
  du = ub - ua
  slope = (ib - ia) / jnp.where(jnp.abs(du) > 1e-9, du, 1e-9)
  lo, hi = jnp.minimum(ua, ub), jnp.maximum(ua, ub)
  u = bins[:, None]  # (n, 1)
  covered = visible[None, :] & (u >= lo[None, :]) & (u <= hi[None, :])
  inv = jnp.where(covered, ia[None, :] + (u - ua[None, :]) * slope[None, :], 0.0)
  return jnp.max(inv, axis=-1)


def make_lidar(scene: scene_lib.Scene, n_beams: int = 19, max_range: float = 100.0) -> Callable:
  """Returns lidar(origin (3,), rot (3,3), s, yaw) -> ranges (n_beams,) float32.

  Beams at angles linspace(-90, 90, n_beams) degrees from the site's +x axis,
  counter-clockwise about its +z, in the site's x-y plane; ranges in meters,
  clipped at max_range.
  """
  walls_j = _padded_walls(scene.walls)
  culling = build_culling(scene.track, scene.walls, math.radians(92.0), max_range, 3.0)
  ang = np.radians(np.linspace(-90.0, 90.0, n_beams))
  local = jnp.asarray(np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1), jnp.float32)
  height = scene_lib.WALL_HEIGHT

  def lidar(origin, rot, s, yaw):
    segs = _candidates(culling, walls_j, s, yaw)
    d = local @ rot.T  # (R, 3) world directions, unit length
    t = _ray_segments(origin[:2], d[:, :2], segs)
    z = origin[2] + t * d[:, 2:3]
    t = jnp.where((z >= 0.0) & (z <= height), t, jnp.inf)
    return jnp.minimum(jnp.min(t, axis=-1), max_range).astype(jnp.float32)

  lidar.culling = culling
  return lidar


def make_camera(
  scene: scene_lib.Scene,
  mount_pos,
  mount_rot,
  width: int = 64,
  height: int = 64,
  fovy: float = scene_lib.CAMERA_FOVY,
  view_range: float = 150.0,
  n_bins: int = 96,
) -> Callable:
  """Returns camera(xy (2,), yaw, s) -> image (H, W, 3) uint8 for a pinhole camera rigidly mounted
  on the planar chassis (body frame at height CHASSIS_Z0, pose xy and yaw).

  mount_pos (3,) and mount_rot (3, 3) are the camera's position and camera-to-body rotation in
  the chassis frame. The chassis only translates in x-y and turns about z, so every pixel ray's
  geometry relative to the camera's heading (its u coordinate, its inverse forward length, its
  ground hit in the body frame) is static and prepared here; a frame then costs one wall table,
  two lookups and one texture gather per pixel.
  """
  mount_pos, mount_rot = np.asarray(mount_pos, np.float64), np.asarray(mount_rot, np.float64)
  tan_y = math.tan(math.radians(fovy) / 2)
  tan_x = tan_y * width / height
  xs = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_x
  ys = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_y
  u_max = tan_x / max(math.cos(math.radians(30.0)) - tan_y * math.sin(math.radians(30.0)), 0.2)
  bins = np.linspace(-u_max, u_max, n_bins)
  # static pixel rays in the body frame, (H, W) per component, and the camera's heading in it
  d = [mount_rot[k, 0] * xs[None, :] + mount_rot[k, 1] * ys[:, None] - mount_rot[k, 2] for k in range(3)]
  heading = math.atan2(-mount_rot[1, 2], -mount_rot[0, 2])
  fwd_b, lat_b = np.array([math.cos(heading), math.sin(heading)]), np.array([-math.sin(heading), math.cos(heading)])
  f = d[0] * fwd_b[0] + d[1] * fwd_b[1]
  ahead = f > 1e-6
  inv_f = 1.0 / np.where(ahead, f, 1.0)
  x = np.clip(((d[0] * lat_b[0] + d[1] * lat_b[1]) * inv_f - bins[0]) / (bins[1] - bins[0]), 0.0, n_bins - 1.001)
  i0 = x.astype(np.int32)
  # a wall at inverse depth q > 0 is hit at height z = oz + c / q: 0 <= z <= WALL_HEIGHT <=> the two lines below
  oz = scene_lib.CHASSIS_Z0 + mount_pos[2]
  c = d[2] * inv_f
  wall_h = scene_lib.WALL_HEIGHT
  # ground hit (plane z = 0) in the body frame, relative to the camera, in texels
  g = scene.ground
  down = d[2] < 0
  tg = -oz / np.where(down, d[2], -1.0)
  gp = np.stack([tg * d[0], tg * d[1]], -1) / g.texel
  rows, cols = g.labels.shape
  sky_id, wall_id = len(scene_lib.PALETTE), len(scene_lib.PALETTE) + 1
  colours = jnp.asarray(
    np.concatenate([scene_lib.PALETTE, scene_lib.SKY_RGB[None], scene_lib.WALL_RGB[None]]), jnp.uint8
  )
  f32 = lambda a: jnp.asarray(a, jnp.float32)
  i0_j, frac_j, c_j, gp_j = jnp.asarray(i0), f32(x - i0), f32(c), f32(gp)
  ahead_j, down_j = jnp.asarray(ahead), jnp.asarray(down)
  bins_j, walls_j = f32(bins), _padded_walls(scene.walls)
  labels = jnp.asarray(g.labels.reshape(-1))
  lo = f32(g.lo)
  culling = build_culling(scene.track, scene.walls, math.atan(u_max) + math.radians(2.0), view_range, 3.0)

  def camera(xy, yaw, s):
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    origin = xy + jnp.stack([cy * mount_pos[0] - sy * mount_pos[1], sy * mount_pos[0] + cy * mount_pos[1]])
    cam_yaw = yaw + heading
    fwd = jnp.stack([jnp.cos(cam_yaw), jnp.sin(cam_yaw)])
    lat = jnp.stack([-fwd[1], fwd[0]])
    segs = _candidates(culling, walls_j, s, cam_yaw)
    inv = _wall_inverse_depth(origin, fwd, lat, segs, bins_j)
    inv = jnp.where(inv >= 1.0 / view_range, inv, 0.0)  # (n_bins,) inverse wall depth
    q = inv[i0_j] + frac_j * (inv[i0_j + 1] - inv[i0_j])
    hit_wall = ahead_j & (q > 0) & (oz * q + c_j >= 0) & ((wall_h - oz) * q - c_j >= 0)
    a = (origin - lo) / g.texel
    gx = a[0] + cy * gp_j[..., 0] - sy * gp_j[..., 1]
    gy = a[1] + sy * gp_j[..., 0] + cy * gp_j[..., 1]
    on_ground = down_j & (gx >= 0) & (gx < cols) & (gy >= 0) & (gy < rows)
    cidx = jnp.clip(gx.astype(jnp.int32), 0, cols - 1)
    ridx = jnp.clip(rows - 1 - gy.astype(jnp.int32), 0, rows - 1)
    label = jnp.where(on_ground, labels[ridx * cols + cidx].astype(jnp.int32), sky_id)
    return colours[jnp.where(hit_wall, wall_id, label)]

  camera.culling = culling
  return camera
