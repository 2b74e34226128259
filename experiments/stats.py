"""Aggregate scores with 95% stratified bootstrap intervals, and the verdicts of claims that
compare two of them (rliable: Agarwal et al., *Deep RL at the Edge of the Statistical Precipice*,
NeurIPS 2021).

A score matrix is (runs, tasks): a run is one training seed, a task one held-out start (the same
starts for every seed, so column m of two runs' matrices is the same start). The aggregate is the
interquartile mean (IQM) over all runs and tasks. Its interval comes from rliable's stratified
bootstrap, which resamples the runs with replacement within each task.

    est = iqm_interval(scores)                       # Estimate(point, low, high)
    diff = compare(sd, naive)                        # IQM(sd) - IQM(naive), runs of each resampled
    verdict(diff, direction=+1)                      # "holds" | "contradicted" | "inconclusive"

rliable draws its bootstrap indices from NumPy's global generator; `seed` seeds it for the one
call and puts the caller's state back, so an estimate is a function of its inputs and its seed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Callable

import numpy as np
import scipy.stats
from rliable import library, metrics

CONFIDENCE = 0.95
"""Coverage of every interval."""
REPS = 10_000
"""Bootstrap replications per interval (rliable's default is 50,000; 10,000 moves the bounds of
the matrices here by well under their width)."""
VERDICTS = ("holds", "contradicted", "inconclusive")
"""The verdict of a claim, from the interval of its effect (`verdict`)."""


@dataclasses.dataclass(frozen=True)
class Estimate:
  """A point estimate and its 95% interval; NaN bounds where the statistic is undefined (a ratio
  whose denominator's IQM is not positive in some resample)."""

  point: float
  low: float
  high: float

  def side(self, value: float) -> int:
    """+1 when the interval lies above `value`, -1 below, 0 when it contains it or is undefined."""
    if not (math.isfinite(self.low) and math.isfinite(self.high)):
      return 0
    return 1 if self.low > value else -1 if self.high < value else 0

  def text(self, digits: int = 2) -> str:
    """'1.23 [0.45, 2.01]' ('n/a' bounds when undefined)."""
    bound = lambda v: f"{v:.{digits}f}" if math.isfinite(v) else "n/a"
    return f"{bound(self.point)} [{bound(self.low)}, {bound(self.high)}]"


def _matrix(scores, name: str) -> np.ndarray:
  """scores as a finite float (runs, tasks) matrix; ValueError naming `name` otherwise."""
  m = np.asarray(scores, np.float64)
  if m.ndim != 2 or m.shape[0] < 1 or m.shape[1] < 1:
    raise ValueError(f"{name}: a (runs, tasks) matrix with at least one of each, got shape {m.shape}")
  if not np.all(np.isfinite(m)):
    raise ValueError(f"{name}: scores must be finite")
  return m


def _check_reps(reps: int) -> None:
  if not isinstance(reps, int) or isinstance(reps, bool) or reps < 100:
    raise ValueError(f"reps: an int >= 100, got {reps!r}")


@contextlib.contextmanager
def _seeded(seed: int):
  """NumPy's global generator seeded with `seed` inside, the caller's state restored after."""
  state = np.random.get_state()
  np.random.seed(seed)
  try:
    yield
  finally:
    np.random.set_state(state)


def iqm(scores) -> float:
  """Interquartile mean of every entry of a (runs, tasks) matrix (the 25% trimmed mean)."""
  return float(metrics.aggregate_iqm(_matrix(scores, "scores")))


def _estimate(point: float, interval: np.ndarray) -> Estimate:
  low, high = (float(v) for v in np.asarray(interval).reshape(2))
  return Estimate(float(point), low, high)


def effect(func: Callable[..., float], *matrices, reps: int = REPS, seed: int = 0) -> Estimate:
  """func(*matrices), a statistic of one or more (runs, tasks) score matrices, with a 95% interval
  from rliable's stratified bootstrap: the runs of each matrix are resampled with replacement
  within each task, independently of the other matrices. NaN bounds when func is not finite on
  some resample."""
  if not matrices:
    raise ValueError("effect: at least one score matrix")
  ms = tuple(_matrix(m, f"matrix {i}") for i, m in enumerate(matrices))
  _check_reps(reps)
  wrapped = lambda *xs: np.array([func(*xs)], np.float64)
  data = ms[0] if len(ms) == 1 else ms
  with _seeded(seed), np.errstate(invalid="ignore", divide="ignore"):
    points, intervals = library.get_interval_estimates(
      {"x": data}, wrapped, reps=reps, confidence_interval_size=CONFIDENCE
    )
  est = _estimate(points["x"][0], intervals["x"])
  if not (math.isfinite(est.low) and math.isfinite(est.high)):
    return Estimate(est.point, math.nan, math.nan)
  return est


def iqms(scores: np.ndarray) -> np.ndarray:
  """The IQM over the first two axes of a (runs, tasks, k) array: k IQMs."""
  x = np.asarray(scores, np.float64)
  return scipy.stats.trim_mean(x.reshape(x.shape[0] * x.shape[1], -1), 0.25, axis=0)


def ratios_to(stack, ref, reps: int = REPS, seed: int = 0) -> list:
  """[Estimate of IQM(stack[..., j]) / IQM(ref)] for every j of a (runs, tasks, k) stack of score
  matrices, against one (runs, tasks) reference, from one rliable call (each entry of the stack
  and of ref resampled as rliable does, so every interval is the pointwise one); NaN where IQM(ref)
  is not positive in some resample."""
  x = np.asarray(stack, np.float64)
  if x.ndim != 3 or not np.all(np.isfinite(x)):
    raise ValueError(f"stack: a finite (runs, tasks, k) array, got shape {x.shape}")
  r = _matrix(ref, "ref")
  _check_reps(reps)

  def func(a, b):
    den = metrics.aggregate_iqm(b)
    return iqms(a) / den if den > 0 else np.full(a.shape[-1], np.nan)

  with _seeded(seed), np.errstate(invalid="ignore", divide="ignore"):
    points, intervals = library.get_interval_estimates(
      {"x": (x, r)}, func, reps=reps, confidence_interval_size=CONFIDENCE
    )
  low, high = np.asarray(intervals["x"], np.float64)
  if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
    low, high = np.full_like(low, np.nan), np.full_like(high, np.nan)
  return [Estimate(float(p), float(lo), float(hi)) for p, lo, hi in zip(points["x"], low, high)]


def iqm_interval(scores, reps: int = REPS, seed: int = 0) -> Estimate:
  """IQM of a (runs, tasks) matrix and its 95% stratified bootstrap interval."""
  return effect(metrics.aggregate_iqm, scores, reps=reps, seed=seed)


def curve_intervals(values, reps: int = REPS, seed: int = 0) -> tuple:
  """(iqm, low, high) arrays at every point of a (runs, points) matrix of learning curves: the IQM
  over runs at each point and its pointwise 95% bootstrap interval, every point from one rliable
  call on the (runs, 1, points) array (rliable draws a run for each entry, so each point is
  resampled on its own)."""
  m = _matrix(values, "values")
  _check_reps(reps)
  with _seeded(seed):
    points, intervals = library.get_interval_estimates(
      {"x": m[:, None, :]}, iqms, reps=reps, confidence_interval_size=CONFIDENCE
    )
  low, high = np.asarray(intervals["x"], np.float64)
  return np.asarray(points["x"], np.float64), low, high


def ratio_of_iqms(x: np.ndarray, y: np.ndarray) -> float:
  """IQM(x) / IQM(y); NaN unless IQM(y) > 0."""
  den = metrics.aggregate_iqm(y)
  return float(metrics.aggregate_iqm(x) / den) if den > 0 else math.nan


_EFFECTS: dict[str, Callable[[np.ndarray, np.ndarray], float]] = {
  "difference": lambda x, y: float(metrics.aggregate_iqm(x) - metrics.aggregate_iqm(y)),
  "ratio": ratio_of_iqms,
}


def compare(x, y, kind: str = "difference", reps: int = REPS, seed: int = 0) -> Estimate:
  """IQM(x) - IQM(y) (kind 'difference') or IQM(x) / IQM(y) ('ratio') and its 95% interval
  (`effect`). x and y are (runs, tasks) matrices over the same tasks; their run counts may differ."""
  if kind not in _EFFECTS:
    raise ValueError(f"kind: one of {sorted(_EFFECTS)}, got {kind!r}")
  a, b = _matrix(x, "x"), _matrix(y, "y")
  if a.shape[1] != b.shape[1]:
    raise ValueError(f"x and y: the same tasks (columns), got {a.shape[1]} and {b.shape[1]}")
  return effect(_EFFECTS[kind], a, b, reps=reps, seed=seed)


def verdict(est: Estimate, direction: int = 1, no_effect: float = 0.0) -> str:
  """'holds' when the interval excludes `no_effect` in the claimed direction (+1: the effect is
  above it, -1: below), 'contradicted' when it excludes it in the other, 'inconclusive' otherwise."""
  if direction not in (1, -1):
    raise ValueError(f"direction: +1 or -1, got {direction!r}")
  side = est.side(no_effect)
  return "inconclusive" if side == 0 else "holds" if side == direction else "contradicted"


def all_of(verdicts) -> str:
  """The verdict of a claim made of several comparisons (an ordering A > B > C): 'holds' when
  every one holds, 'contradicted' when any is contradicted, 'inconclusive' otherwise."""
  verdicts = list(verdicts)
  bad = [v for v in verdicts if v not in VERDICTS]
  if not verdicts or bad:
    raise ValueError(f"verdicts: a non-empty list of {VERDICTS}, got {verdicts!r}")
  if "contradicted" in verdicts:
    return "contradicted"
  return "holds" if all(v == "holds" for v in verdicts) else "inconclusive"


def per_seed(values) -> np.ndarray:
  """One value per training seed (a metric measured once per policy) as a (runs, 1) matrix."""
  return np.asarray(values, np.float64).reshape(-1, 1)
