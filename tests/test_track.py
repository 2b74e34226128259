"""Tests for mjx_racer.sim.track: exact projection on a circle, projection round trips, loading,
and a clear TrackError naming the file and the field for every kind of bad input."""

import json
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.sim.track import MAX_WIDTH, Track, TrackError, load_track, make_projector, shipped_tracks

R = 60.0


def circle(radius=R, n=72, width=10.0, name="circle"):
  th = 2 * np.pi * np.arange(n) / n
  return {"name": name, "width": width, "points": np.stack([radius * np.cos(th), radius * np.sin(th)], -1).tolist()}


def c_shape(width):
  """A 'C': outer arc r=100 (CCW, 20..340 deg), cap r=20, inner arc r=60 (CW), cap r=20.

  The centerline's two cap ends are 14.7 m apart, so for width >= ~15 m their
  boundaries overlap while every corner radius (>= 20 m) stays above half the width.
  """
  pts = [100 * np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(20, 341, 10))]
  c = 80 * np.array([np.cos(np.radians(340)), np.sin(np.radians(340))])
  pts += [c + 20 * np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(340 + 30, 520, 30))]
  pts += [60 * np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(340, 19, -10))]
  c = 80 * np.array([np.cos(np.radians(20)), np.sin(np.radians(20))])
  pts += [c + 20 * np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(200 + 30, 380, 30))]
  return {"name": "c-shape", "width": width, "points": np.round(pts, 4).tolist()}


def figure_eight():
  th = 2 * np.pi * np.arange(40) / 40
  return {"name": "eight", "width": 5.0, "points": np.stack([100 * np.sin(th), 50 * np.sin(2 * th)], -1).tolist()}


# --- projection -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def circle_track():
  return load_track(circle())


def test_circle_geometry(circle_track):
  t = circle_track
  assert t.length == pytest.approx(2 * np.pi * R, rel=1e-5)
  assert t.min_radius == pytest.approx(R, rel=1e-3)
  np.testing.assert_allclose(np.linalg.norm(t.xy, axis=1), R, atol=1e-3)
  np.testing.assert_allclose(t.curvature, 1.0 / R, rtol=1e-3)  # CCW: turning left
  np.testing.assert_allclose(np.diff(t.s), t.ds, rtol=1e-9)


def test_projection_is_exact_on_a_circle(circle_track):
  """For a CCW circle: s = R * angle, lateral (+ left = inward) = R - r, tangent = angle + 90 deg."""
  rng = np.random.default_rng(0)
  angle = rng.uniform(0.0, 2 * np.pi, 300)
  r = R + rng.uniform(-5.0, 5.0, 300)
  pos = np.stack([r * np.cos(angle), r * np.sin(angle)], -1)
  s, lateral, heading = (
    np.asarray(x, np.float64)
    for x in jax.jit(jax.vmap(make_projector(circle_track)))(jnp.asarray(pos, jnp.float32))[:3]
  )
  ds = (s - R * angle + 0.5 * circle_track.length) % circle_track.length - 0.5 * circle_track.length
  assert np.abs(ds).max() < 2e-3 * R / 60 + 1e-3
  np.testing.assert_allclose(lateral, R - r, atol=2e-3)
  dh = (heading - angle - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
  assert np.abs(dh).max() < 1e-4


@pytest.mark.parametrize("name", ["tiny", "oval"])
def test_projection_round_trip(name):
  """Any on-track point equals centerline(s) + lateral * normal(s), and the tangent is the heading there."""
  track = load_track(name)
  rng = np.random.default_rng(1)
  i = rng.integers(0, len(track.s), 200)
  frac = rng.uniform(0.0, 1.0, 200)  # between samples, so the projection must interpolate
  j = (i + 1) % len(track.s)
  base = track.xy[i] + frac[:, None] * (track.xy[j] - track.xy[i])
  lat = rng.uniform(-0.5, 0.5, 200) * track.width
  nrm = track.normal[i]
  pos = base + lat[:, None] * nrm
  s, lateral, heading = (
    np.asarray(x, np.float64) for x in jax.jit(jax.vmap(make_projector(track)))(jnp.asarray(pos, jnp.float32))[:3]
  )
  expect_s = track.s[i] + frac * track.ds
  err_s = (s - expect_s + 0.5 * track.length) % track.length - 0.5 * track.length
  chord_err = track.ds**2 * np.abs(track.curvature).max() + 0.01  # linear interpolation between samples
  assert np.abs(err_s).max() < 0.05 + chord_err * 5
  np.testing.assert_allclose(lateral, lat, atol=chord_err + 0.02)
  turn = (track.heading[j] - track.heading[i] + np.pi) % (2 * np.pi) - np.pi
  dh = (heading - track.heading[i] - frac * turn + np.pi) % (2 * np.pi) - np.pi
  assert np.abs(dh).max() < 0.03  # osculating-circle approximation where the curvature varies


# --- loading --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", shipped_tracks())
def test_shipped_tracks_load_by_name_and_path(name, tmp_path):
  track = load_track(name)
  assert isinstance(track, Track) and track.name == name and track.length > 100
  assert track.min_radius > 0.5 * track.width
  again = load_track(track.source)
  np.testing.assert_array_equal(again.xy, track.xy)
  copy = tmp_path / "copy.json"
  copy.write_text(json.dumps(track.to_json()))
  np.testing.assert_allclose(load_track(copy).xy, track.xy, atol=1e-9)
  assert load_track(track) is track


def test_shipped_names_include_the_five_tracks():
  assert {"tiny", "oval", "training", "testing", "transfer"} <= set(shipped_tracks())


def test_transfer_track_matches_docs():
  """The held-out circuit as docs/tracks.md lists it: 12 m wide, 2182 m long, corners no tighter than 18.6 m."""
  track = load_track("transfer")
  assert track.name == "transfer" and track.width == 12.0
  assert track.length == pytest.approx(2182.0, abs=1.0)
  assert track.min_radius == pytest.approx(18.6, abs=0.05)


def test_shipped_tracks_are_package_data():
  """Found through importlib.resources, as an installed wheel finds them, not by a path beside the clone."""
  packaged = resources.files("mjx_racer") / "tracks"
  names = sorted(p.name[: -len(".json")] for p in packaged.iterdir() if p.name.endswith(".json"))
  assert {"tiny", "training", "testing"} <= set(names) and shipped_tracks() == names
  assert load_track("training").source == str(packaged / "training.json")


def test_package_tracks_are_the_top_level_tracks_folder():
  """mjx_racer/tracks links to tracks/, the one copy of the JSON files (pyproject's package-data ships it)."""
  repo = Path(__file__).resolve().parent.parent
  assert (repo / "mjx_racer" / "tracks").resolve() == (repo / "tracks").resolve()


def test_widest_allowed_width_loads():
  assert load_track(circle(radius=200.0, width=MAX_WIDTH)).width == MAX_WIDTH
  assert load_track(c_shape(8.0)).width == 8.0  # the C itself is fine when narrow


# --- bad input ------------------------------------------------------------------------------


def _with(**changes):
  data = json.loads(json.dumps(circle()))
  for k, v in changes.items():
    if v is _DROP:
      del data[k]
    else:
      data[k] = v
  return json.dumps(data)


_DROP = object()
_PTS = circle()["points"]

BAD_FILES = {
  # id: (file text, field the message must name or None, words the message must contain)
  "not_json": ('{"name": "x", "width": 10, points: []}', None, "JSON"),
  "truncated_json": ('{"name": "x", "width": 10, "points": [[0, 0], [1', None, "JSON"),
  "empty_file": ("", None, "empty"),
  "whitespace_file": ("  \n", None, "empty"),
  "top_level_list": (json.dumps(_PTS), None, "object"),
  "top_level_string": ('"tiny"', None, "object"),
  "missing_name": (_with(name=_DROP), "name", "missing"),
  "missing_width": (_with(width=_DROP), "width", "missing"),
  "missing_points": (_with(points=_DROP), "points", "missing"),
  "name_not_str": (_with(name=7), "name", "string"),
  "name_empty": (_with(name=" "), "name", "string"),
  "width_string": (_with(width="10"), "width", "number"),
  "width_bool": (_with(width=True), "width", "number"),
  "width_null": (_with(width=None), "width", "number"),
  "width_zero": (_with(width=0), "width", "(0, 50]"),
  "width_negative": (_with(width=-3.0), "width", "(0, 50]"),
  "width_too_big": (_with(width=50.5), "width", "(0, 50]"),
  "width_nan": (_with(width=float("nan")), "width", "width"),
  "width_infinite": (_with(width=float("inf")), "width", "width"),
  "points_not_list": (_with(points="0,0 1,1"), "points", "list"),
  "points_object": (_with(points={"x": [0, 1]}), "points", "list"),
  "point_not_pair": (_with(points=_PTS[:5] + [[1.0, 2.0, 3.0]] + _PTS[6:]), "points[5]", "pair"),
  "point_scalar": (_with(points=[5.0] + _PTS[1:]), "points[0]", "pair"),
  "coordinate_string": (_with(points=_PTS[:3] + [["1", 2.0]] + _PTS[4:]), "points[3]", "number"),
  "coordinate_bool": (_with(points=_PTS[:3] + [[True, 2.0]] + _PTS[4:]), "points[3]", "number"),
  "coordinate_null": (_with(points=_PTS[:3] + [[None, 2.0]] + _PTS[4:]), "points[3]", "number"),
  "coordinate_nan": (_with(points=_PTS[:2] + [[float("nan"), 0.0]] + _PTS[3:]), "points[2]", "non-finite"),
  "coordinate_infinity": (_with(points=_PTS[:2] + [[0.0, float("-inf")]] + _PTS[3:]), "points[2]", "non-finite"),
  "coordinate_absurd": (_with(points=_PTS[:2] + [[1e9, 0.0]] + _PTS[3:]), "points[2]", "absurd"),
  "three_points": (_with(points=[[0, 0], [10, 0], [10, 10]]), "points", "at least 4 distinct"),
  "no_points": (_with(points=[]), "points", "at least 4 distinct"),
  "repeated_points": (
    _with(points=[[0, 0], [0, 0], [10, 0], [10, 10], [10, 10], [0, 0]]),
    "points",
    "at least 4 distinct",
  ),
  "back_and_forth": (_with(points=[[0, 0], [50, 0], [0, 0], [50, 0]]), "points", "at least 4 distinct"),
  "figure_eight": (json.dumps(figure_eight()), "points", "self-intersecting"),
  "width_too_large_for_corner": (
    _with(points=load_track("tiny").points.tolist(), width=32.0),
    "width",
    "too large for the corner",
  ),
  "parts_too_close": (json.dumps(c_shape(20.0)), "width", "too close"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_track_file_gives_clear_error(case, tmp_path):
  text, field, words = BAD_FILES[case]
  path = tmp_path / f"{case}.json"
  path.write_text(text)
  with pytest.raises(TrackError) as err:
    load_track(str(path))
  msg = str(err.value)
  assert isinstance(err.value, ValueError)
  assert str(path) in msg, f"message does not name the file: {msg}"
  if field is not None:
    assert f"'{field}'" in msg, f"message does not name field {field!r}: {msg}"
  assert words.lower() in msg.lower(), f"message does not say {words!r}: {msg}"
  assert "\n" not in msg, "one line"


def test_bad_dict_and_missing_file_and_unreadable_file(tmp_path):
  with pytest.raises(TrackError, match="'width'"):
    load_track(dict(circle(), width="wide"))
  with pytest.raises(TrackError, match="no such file or shipped track.*tiny"):
    load_track("no_such_track")
  with pytest.raises(TrackError, match="no such file"):
    load_track(tmp_path / "missing.json")
  binary = tmp_path / "binary.json"
  binary.write_bytes(b"\xff\xfe\x00garbage")
  with pytest.raises(TrackError, match="binary.json"):
    load_track(binary)
  with pytest.raises(TrackError, match="no such file"):
    load_track(tmp_path)  # a directory


def _every_pair_first_crossing(p, q=None):
  """The first segment of p crossing a segment of q (or a non-adjacent one of p), every pair tested."""
  same = q is None
  q = p if same else q
  a, b, c, d = p[:, None], np.roll(p, -1, 0)[:, None], q[None], np.roll(q, -1, 0)[None]

  def orient(u, v, w):
    return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

  cross = (orient(a, b, c) * orient(a, b, d) < 0) & (orient(c, d, a) * orient(c, d, b) < 0)
  if same:
    gap = np.abs(np.arange(len(p))[:, None] - np.arange(len(q))[None])
    cross &= (gap > 1) & (gap < len(p) - 1)
  rows = np.nonzero(cross.any(axis=1))[0]
  return int(rows[0]) if len(rows) else None


def test_first_crossing_finds_the_segment_that_every_pair_finds():
  """The bounding-box prefilter of track._first_crossing drops only pairs that cannot cross: on
  random closed polylines of 300-700 points (blocks of 256 and a partial one), with and without a
  second polyline, it returns the index a test of every pair returns."""
  from mjx_racer.sim.track import _first_crossing

  rng = np.random.default_rng(0)
  found = 0
  for k in range(12):
    n = int(rng.integers(300, 700))
    th = np.sort(rng.uniform(0, 2 * np.pi, n))
    radius = 100 + np.cumsum(rng.normal(0, 0.4 + k, n))  # wobbles more as k grows: some cross
    p = np.stack([radius * np.cos(th), radius * np.sin(th)], -1)
    q = p[::-1] * 0.97 + rng.normal(0, 1, 2)
    for args in ((p,), (p, q)):
      expected = _every_pair_first_crossing(*args)
      assert _first_crossing(*args) == expected
      found += expected is not None
  assert 0 < found < 24, "the cases include polylines that cross and ones that do not"
  th = 2 * np.pi * np.arange(512) / 512  # a figure eight: its lobes, blocks of 256, meet where they cross
  eight = np.stack([100 * np.sin(th), 50 * np.sin(2 * th)], -1)
  for shift in range(-8, 9):
    rolled = np.roll(eight, shift, axis=0)
    assert _first_crossing(rolled) == _every_pair_first_crossing(rolled) is not None
