"""Race tracks: loading, validation, the smooth closed centerline and jittable queries.

A track file is JSON: ``{"name": str, "width": float, "points": [[x, y], ...]}``.
The points are control points of a closed centerline, in meters, in driving
order. The centerline is the periodic cubic spline through them (chord-length
parameterised), resampled at a uniform arc-length step. Everything here is
NumPy and runs once when an environment is built; ``make_projector`` returns
the one jittable query the environment needs per step.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Callable, Tuple, Union

import jax.numpy as jnp
import numpy as np
from scipy.interpolate import CubicSpline

MAX_COORD = 1.0e5  # 100 km: anything beyond this is a unit mistake.
MAX_WIDTH = 50.0


def _shipped_dir():
  """The shipped tracks' folder: package data, so an installed wheel finds them as a clone does."""
  override = os.environ.get("MJX_RACER_TRACKS")  # another folder of tracks instead
  return Path(override) if override else resources.files("mjx_racer") / "tracks"


TRACKS_DIR = _shipped_dir()


class TrackError(ValueError):
  """A track file or track description is invalid; the message says where and why."""


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
  """A validated track with its resampled centerline (all NumPy, static).

  Attributes:
    name: track name.
    width: track width in meters (wall to wall).
    points: control points (P, 2).
    xy: centerline samples at uniform arc length (S, 2).
    s: arc length of each sample (S,), s[0] = 0 at points[0].
    heading: tangent heading of each sample, radians (S,).
    curvature: signed curvature of each sample, 1/m (S,), > 0 turning left.
    length: lap length in meters.
    source: file the track came from ('' if built in memory).
  """

  name: str
  width: float
  points: np.ndarray
  xy: np.ndarray
  s: np.ndarray
  heading: np.ndarray
  curvature: np.ndarray
  length: float
  source: str = ""

  @property
  def ds(self) -> float:
    return self.length / len(self.s)

  @property
  def normal(self) -> np.ndarray:
    """Left unit normal of each sample (S, 2)."""
    return np.stack([-np.sin(self.heading), np.cos(self.heading)], -1)

  def boundary(self, side: int, offset: float = 0.0) -> np.ndarray:
    """Edge polyline (S, 2): side=+1 left, -1 right, pushed `offset` m outward."""
    return self.xy + side * (0.5 * self.width + offset) * self.normal

  @property
  def min_radius(self) -> float:
    return float(1.0 / max(np.abs(self.curvature).max(), 1e-12))

  @property
  def start_pose(self) -> Tuple[np.ndarray, float]:
    """Start position points[0] and heading toward points[1]."""
    d = self.points[1] - self.points[0]
    return self.points[0].copy(), float(math.atan2(d[1], d[0]))

  def to_json(self) -> dict:
    return {"name": self.name, "width": self.width, "points": self.points.tolist()}

  def bounds(self, margin: float) -> Tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi) around both edges plus `margin` meters."""
    edges = np.concatenate([self.boundary(1), self.boundary(-1)])
    return edges.min(0) - margin, edges.max(0) + margin


def shipped_tracks() -> list:
  """Names of the shipped tracks (the package's tracks/ folder), sorted."""
  if not TRACKS_DIR.is_dir():
    return []
  return sorted(p.name[: -len(".json")] for p in TRACKS_DIR.iterdir() if p.name.endswith(".json"))


def load_track(track: Union[str, os.PathLike, dict, Track]) -> Track:
  """Loads a track by shipped name, path to a JSON file, dict, or passes a Track through.

  Raises:
    TrackError: with a message naming the file and the field that is wrong.
  """
  if isinstance(track, Track):
    return track
  if isinstance(track, dict):
    return from_dict(track, source="<dict>")
  text, source = _read(str(track))
  if not text.strip():
    raise TrackError(f"{source}: the file is empty; a track is a JSON object with fields name, width, points")
  try:
    data = json.loads(text)
  except json.JSONDecodeError as e:
    raise TrackError(f"{source}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
  return from_dict(data, source=source)


def _read(ref: str) -> Tuple[str, str]:
  """(text, source) of a track file given by path, or by name among the shipped tracks."""
  path = Path(ref)
  if not path.suffix and not path.exists():
    path = TRACKS_DIR / f"{ref}.json"
  if not path.is_file():
    shipped = ", ".join(shipped_tracks()) or f"none in {TRACKS_DIR}"
    raise TrackError(f"track '{ref}': no such file or shipped track (shipped: {shipped})")
  try:
    return path.read_text(), str(path)
  except (OSError, UnicodeDecodeError) as e:
    raise TrackError(f"{path}: cannot read track file ({e})") from None


def from_dict(data, source: str = "<dict>") -> Track:
  """Validates a parsed track description and builds the Track."""
  name, width, points = _check_fields(data, source)
  return _build(name, width, points, source)


def _check_fields(data, src: str):
  if not isinstance(data, dict):
    raise TrackError(f"{src}: top level must be a JSON object with keys name, width, points; got {type(data).__name__}")
  for key in ("name", "width", "points"):
    if key not in data:
      raise TrackError(f"{src}: missing field '{key}' (a track needs name, width and points)")
  name, width, pts = data["name"], data["width"], data["points"]
  if not isinstance(name, str) or not name.strip():
    raise TrackError(f"{src}: field 'name' must be a non-empty string, got {name!r}")
  if isinstance(width, bool) or not isinstance(width, (int, float)):
    raise TrackError(f"{src}: field 'width' must be a number in meters, got {type(width).__name__}")
  if not math.isfinite(width) or not 0.0 < width <= MAX_WIDTH:
    raise TrackError(f"{src}: field 'width' must be in (0, {MAX_WIDTH:g}] meters, got {width}")
  if not isinstance(pts, list):
    raise TrackError(f"{src}: field 'points' must be a list of [x, y] pairs, got {type(pts).__name__}")
  for i, p in enumerate(pts):
    if not isinstance(p, list) or len(p) != 2:
      raise TrackError(f"{src}: field 'points[{i}]' must be an [x, y] pair, got {p!r}")
    for v in p:
      if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TrackError(f"{src}: field 'points[{i}]' must hold numbers, got {p!r}")
      if not math.isfinite(v) or abs(v) > MAX_COORD:
        raise TrackError(
          f"{src}: field 'points[{i}]' has a non-finite or absurd coordinate {v} (|x|, |y| <= {MAX_COORD:g} m)"
        )
  return name, float(width), np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _dedupe(points: np.ndarray) -> np.ndarray:
  keep = np.linalg.norm(points - np.roll(points, 1, axis=0), axis=1) > 1e-6
  if len(points) and not keep.any():
    keep[0] = True
  return points[keep]


def _build(name: str, width: float, points: np.ndarray, src: str) -> Track:
  points = _dedupe(points)
  distinct = len(np.unique(np.round(points, 6), axis=0))
  if distinct < 4:
    raise TrackError(f"{src}: field 'points' needs at least 4 distinct points, got {distinct}")
  closed = np.vstack([points, points[:1]])
  chord = np.linalg.norm(np.diff(closed, axis=0), axis=1)
  knots = np.concatenate([[0.0], np.cumsum(chord)])
  spline = CubicSpline(knots, closed, bc_type="periodic")
  fine_t = np.linspace(0.0, knots[-1], 40 * len(points) + int(knots[-1] / 0.1), endpoint=False)
  fine = spline(fine_t)
  seg = np.linalg.norm(np.diff(np.vstack([fine, fine[:1]]), axis=0), axis=1)
  fine_s = np.concatenate([[0.0], np.cumsum(seg)])
  length = float(fine_s[-1])
  n = int(np.clip(round(length / 1.0), 64, 4096))
  s = np.arange(n) * (length / n)
  t = np.interp(s, fine_s, np.append(fine_t, knots[-1]))
  d1, d2 = spline(t, 1), spline(t, 2)
  speed = np.linalg.norm(d1, axis=1)
  if speed.min() < 1e-6 * max(knots[-1], 1.0):
    raise TrackError(
      f"{src}: field 'points' makes the centerline stop and turn back on itself "
      f"(near s={s[int(np.argmin(speed))]:.0f} m)"
    )
  heading = np.arctan2(d1[:, 1], d1[:, 0])
  curvature = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
  track = Track(name, width, points, spline(t), s, heading, curvature, length, src)
  _check_geometry(track, src)
  return track


def _check_geometry(track: Track, src: str) -> None:
  half = 0.5 * track.width
  worst = int(np.argmax(np.abs(track.curvature)))
  if track.min_radius <= half:
    raise TrackError(
      f"{src}: field 'width' {track.width:g} m is too large for the corner at s={track.s[worst]:.0f} m "
      f"(radius {track.min_radius:.1f} m < half width {half:g} m): the boundaries cross themselves"
    )
  hit = _first_crossing(track.xy)
  if hit is not None:
    raise TrackError(f"{src}: field 'points' gives a self-intersecting centerline (near s={track.s[hit]:.0f} m)")
  for label, poly in (("left", track.boundary(1)), ("right", track.boundary(-1))):
    hit = _first_crossing(poly)
    if hit is not None:
      raise TrackError(
        f"{src}: field 'width' {track.width:g} m makes the {label} boundary cross itself "
        f"near s={track.s[hit]:.0f} m (parts of the track are too close)"
      )
  hit = _first_crossing(track.boundary(1), track.boundary(-1))
  if hit is not None:
    raise TrackError(
      f"{src}: field 'width' {track.width:g} m makes the two boundaries cross "
      f"near s={track.s[hit]:.0f} m (parts of the track are too close)"
    )


def _first_crossing(p: np.ndarray, q: np.ndarray | None = None):
  """Index of the first segment of closed polyline p crossing a segment of q (or of p, non-adjacent).

  Each block of 256 segments of p is tested only against the segments of q whose bounding boxes
  overlap the block's: segments that cross share a point, so no other pair can cross, and a
  block of a circuit overlaps few of its segments (a tenth of the cost of testing every pair).
  """
  same = q is None
  q = p if same else q
  a, b = p, np.roll(p, -1, axis=0)
  c, d = q, np.roll(q, -1, axis=0)
  n = len(p)
  q_lo, q_hi = np.minimum(c, d), np.maximum(c, d)  # (len(q), 2) segment bounding boxes
  for start in range(0, n, 256):
    rows = np.arange(start, min(start + 256, n))
    lo = np.minimum(a[rows], b[rows]).min(axis=0)
    hi = np.maximum(a[rows], b[rows]).max(axis=0)
    near = np.nonzero(np.all((q_lo <= hi) & (q_hi >= lo), axis=1))[0]
    i, j = rows[:, None], near[None, :]
    o1 = _orient(a[i], b[i], c[j])
    o2 = _orient(a[i], b[i], d[j])
    o3 = _orient(c[j], d[j], a[i])
    o4 = _orient(c[j], d[j], b[i])
    cross = (o1 * o2 < 0) & (o3 * o4 < 0)
    if same:
      gap = np.abs(i - j)
      cross &= (gap > 1) & (gap < n - 1)
    hits = np.nonzero(cross.any(axis=1))[0]
    if len(hits):
      return int(start + hits[0])
  return None


def _orient(a, b, c):
  return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def wrap_angle(x):
  """Wraps radians to [-pi, pi) (works on NumPy and JAX arrays)."""
  return (x + np.pi) % (2.0 * np.pi) - np.pi


def make_projector(track: Track, window: int | None = None) -> Callable:
  """Returns project(xy, hint=None) -> (s, lateral, tangent_heading, index) for one position (2,).

  The nearest centerline sample is found by brute force, or, given the previous
  sample index as `hint`, among the `window` samples on either side of it (a car
  moves a few meters per control step). The position is then projected onto
  that sample's osculating circle, which is exact on circular arcs and on
  straights. `lateral` is signed, positive to the left, in meters.
  """
  xy = jnp.asarray(track.xy, jnp.float32)
  s0 = jnp.asarray(track.s, jnp.float32)
  th = jnp.asarray(track.heading, jnp.float32)
  kappa = jnp.asarray(track.curvature, jnp.float32)
  length, n = float(track.length), len(track.xy)
  window = window or int(math.ceil(20.0 / track.ds))
  offsets = jnp.arange(-window, window + 1) if 2 * window + 1 < n else None

  def nearest(pos, hint):
    if hint is None or offsets is None:
      return jnp.argmin(jnp.sum((xy - pos) ** 2, axis=-1))
    cand = jnp.mod(hint + offsets, n)
    return cand[jnp.argmin(jnp.sum((xy[cand] - pos) ** 2, axis=-1))]

  def project(pos: jnp.ndarray, hint=None):
    i = nearest(pos, hint)
    k, h = kappa[i], th[i]
    rel = pos - xy[i]
    a = rel[0] * jnp.cos(h) + rel[1] * jnp.sin(h)  # along the tangent
    b = -rel[0] * jnp.sin(h) + rel[1] * jnp.cos(h)  # along the left normal
    e = 1.0 - k * b
    root = jnp.sqrt((k * a) ** 2 + e**2)
    lateral = (2.0 * b - k * (a**2 + b**2)) / (1.0 + root)
    small = jnp.abs(k) < 1e-6
    along = jnp.where(small, a, jnp.arctan2(k * a, e) / jnp.where(small, 1.0, k))
    s = jnp.mod(s0[i] + along, length)
    return s, lateral, h + k * along, i.astype(jnp.int32)

  return project
