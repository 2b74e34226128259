"""experiments.stats: IQM, stratified bootstrap intervals and claim verdicts, against a NumPy
restatement of the bootstrap."""

import numpy as np
import pytest

from experiments import stats

REPS = 400


def _numpy_bootstrap(seed: int, reps: int, *matrices, effect) -> np.ndarray:
  """Percentile bounds of `effect` over stratified resamples: for each matrix, every (run, task)
  entry takes the score of a run drawn with replacement within the same task (column)."""
  np.random.seed(seed)
  values = []
  for _ in range(reps):
    samples = []
    for m in matrices:
      idx = np.random.choice(m.shape[0], m.shape, replace=True)
      samples.append(m[idx, np.arange(m.shape[1])[None, :]])
    values.append(effect(*samples))
  return np.percentile(values, [2.5, 97.5])


def _iqm(m: np.ndarray) -> float:
  """The mean of the middle half of the sorted entries (n divisible by 4)."""
  v = np.sort(m.ravel())
  q = v.size // 4
  return float(v[q : v.size - q].mean())


def test_iqm_is_the_mean_of_the_middle_half():
  m = np.random.RandomState(0).normal(size=(4, 8))
  assert stats.iqm(m) == pytest.approx(_iqm(m))
  m[0, 0] = 1e6  # an outlier moves the mean, not the IQM
  assert stats.iqm(m) == pytest.approx(_iqm(m)) and stats.iqm(m) < 10


def test_iqm_interval_matches_a_numpy_stratified_bootstrap():
  m = np.random.RandomState(1).normal(size=(5, 8))
  est = stats.iqm_interval(m, reps=REPS, seed=3)
  low, high = _numpy_bootstrap(3, REPS, m, effect=_iqm)
  assert est.point == pytest.approx(_iqm(m))
  assert (est.low, est.high) == pytest.approx((low, high))
  assert est.low < est.point < est.high


def test_the_bootstrap_resamples_runs_within_tasks():
  """Every run scoring task j as j: resampling runs within a task changes nothing, so the
  interval is a point; resampling across tasks would widen it."""
  m = np.tile(np.arange(8.0), (5, 1))
  est = stats.iqm_interval(m, reps=REPS)
  assert est.low == est.high == pytest.approx(est.point)


def test_compare_matches_a_numpy_independent_bootstrap():
  r = np.random.RandomState(2)
  x, y = r.normal(1.0, 1.0, (5, 8)), r.normal(0.0, 1.0, (3, 8))
  est = stats.compare(x, y, reps=REPS, seed=4)
  low, high = _numpy_bootstrap(4, REPS, x, y, effect=lambda a, b: _iqm(a) - _iqm(b))
  assert est.point == pytest.approx(_iqm(x) - _iqm(y))
  assert (est.low, est.high) == pytest.approx((low, high))


def test_ratio_and_its_undefined_case():
  r = np.random.RandomState(5)
  y = r.uniform(1.0, 2.0, (4, 8))
  est = stats.compare(3.0 * y, y, kind="ratio", reps=REPS)
  assert est.point == pytest.approx(3.0) and est.low > 1.0
  assert stats.verdict(est, 1, no_effect=1.0) == "holds"
  zero = stats.compare(y, np.zeros((4, 8)), kind="ratio", reps=REPS)
  assert np.isnan(zero.low) and np.isnan(zero.high)
  assert stats.verdict(zero, 1, no_effect=1.0) == "inconclusive"


def test_verdicts_follow_the_interval():
  r = np.random.RandomState(6)
  y = r.normal(size=(5, 8))
  better = stats.compare(y + 3.0, y, reps=REPS)
  assert stats.verdict(better, +1) == "holds"
  assert stats.verdict(better, -1) == "contradicted"
  same = stats.compare(y, y, reps=REPS)
  assert same.low < 0.0 < same.high
  assert stats.verdict(same, +1) == stats.verdict(same, -1) == "inconclusive"
  worse = stats.compare(y, y + 3.0, reps=REPS)
  assert stats.verdict(worse, -1) == "holds" and worse.high < 0
  assert stats.all_of(["holds", "holds"]) == "holds"
  assert stats.all_of(["holds", "inconclusive"]) == "inconclusive"
  assert stats.all_of(["holds", "inconclusive", "contradicted"]) == "contradicted"
  assert stats.Estimate(1.0, 0.5, 1.5).text() == "1.00 [0.50, 1.50]"


def test_effect_of_several_matrices_matches_a_numpy_bootstrap():
  """A statistic of three matrices (a drop of one policy's score beside another's), each
  resampled on its own."""
  r = np.random.RandomState(8)
  a, b, c = (r.uniform(1.0, 2.0, (4, 8)) for _ in range(3))
  func = lambda x, y, z: _iqm(x) - _iqm(y) / _iqm(z)
  est = stats.effect(func, a, b, c, reps=REPS, seed=5)
  low, high = _numpy_bootstrap(5, REPS, a, b, c, effect=func)
  assert est.point == pytest.approx(func(a, b, c))
  assert (est.low, est.high) == pytest.approx((low, high))
  one = stats.effect(_iqm, stats.per_seed([1.0, 2.0, 3.0, 4.0]), reps=REPS)
  assert one.point == pytest.approx(2.5) and 1.0 <= one.low <= one.high <= 4.0


def test_curve_intervals_are_pointwise_iqms_and_bootstraps():
  values = np.random.RandomState(11).normal(size=(4, 6))
  iqm, low, high = stats.curve_intervals(values, reps=REPS, seed=2)
  for j in range(values.shape[1]):
    assert iqm[j] == pytest.approx(_iqm(values[:, [j]]))
  # rliable draws a run index per entry of the (runs, 1, points) array: per replication, each
  # point gets its own draw of runs
  np.random.seed(2)
  reps = [np.random.choice(4, (4, 1, 6), replace=True) for _ in range(REPS)]
  boot = np.array([[_iqm(values[idx[:, 0, j], j][:, None]) for j in range(6)] for idx in reps])
  assert low == pytest.approx(np.percentile(boot, 2.5, axis=0))
  assert high == pytest.approx(np.percentile(boot, 97.5, axis=0))


def test_ratios_to_one_reference_match_a_numpy_bootstrap():
  r = np.random.RandomState(12)
  stack, ref = r.uniform(0.0, 2.0, (4, 4, 3)), r.uniform(1.0, 2.0, (4, 4))
  ests = stats.ratios_to(stack, ref, reps=REPS, seed=6)
  np.random.seed(6)
  boot = []
  for _ in range(REPS):  # rliable's order: the stack's indices, then the reference's
    ix = np.random.choice(4, stack.shape, replace=True)
    ir = np.random.choice(4, ref.shape, replace=True)
    xs = stack[ix, np.arange(4)[None, :, None], np.arange(3)[None, None, :]]
    rs = ref[ir, np.arange(4)[None, :]]
    boot.append([_iqm(xs[..., j]) / _iqm(rs) for j in range(3)])
  low, high = np.percentile(boot, [2.5, 97.5], axis=0)
  for j, est in enumerate(ests):
    assert est.point == pytest.approx(_iqm(stack[..., j]) / _iqm(ref))
    assert (est.low, est.high) == pytest.approx((low[j], high[j]))
  undefined = stats.ratios_to(stack, np.zeros((4, 4)), reps=REPS)
  assert all(np.isnan(e.low) and np.isnan(e.high) for e in undefined)


def test_seeded_and_leaves_the_global_generator_alone():
  m = np.random.RandomState(7).normal(size=(3, 8))
  np.random.seed(123)
  before = np.random.rand()
  np.random.seed(123)
  a = stats.iqm_interval(m, reps=REPS, seed=9)
  assert np.random.rand() == before
  assert stats.iqm_interval(m, reps=REPS, seed=9) == a
  assert stats.iqm_interval(m, reps=REPS, seed=10) != a


@pytest.mark.parametrize(
  "call, match",
  [
    (lambda: stats.iqm(np.zeros(4)), "matrix"),
    (lambda: stats.iqm(np.zeros((0, 4))), "matrix"),
    (lambda: stats.iqm(np.array([[1.0, np.nan]])), "finite"),
    (lambda: stats.compare(np.zeros((2, 3)), np.zeros((2, 4))), "same tasks"),
    (lambda: stats.compare(np.zeros((2, 3)), np.zeros((2, 3)), kind="log"), "kind"),
    (lambda: stats.iqm_interval(np.zeros((2, 3)), reps=10), "reps"),
    (lambda: stats.verdict(stats.Estimate(0.0, -1.0, 1.0), direction=0), "direction"),
    (lambda: stats.effect(np.mean), "at least one"),
    (lambda: stats.all_of([]), "verdicts"),
    (lambda: stats.all_of(["holds", True]), "verdicts"),
  ],
)
def test_bad_input_names_the_problem(call, match):
  with pytest.raises(ValueError, match=match):
    call()
