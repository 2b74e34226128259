"""Tests for mjx_racer.learn.sensor_dropout: table, validation, sampling law, alpha."""

import itertools

import jax
import numpy as np
import pytest
from scipy import stats

from mjx_racer.learn import sensor_dropout as sd


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_table_is_every_nonempty_subset_once(m):
  table = sd.dropping_configs(m)
  assert table.shape == (2**m - 1, m) and table.dtype == bool
  rows = {tuple(r) for r in table}
  expected = {c for c in itertools.product([False, True], repeat=m) if any(c)}
  assert rows == expected
  assert table[-1].all()


def test_documented_order_for_three_sensors():
  table = sd.dropping_configs(3).astype(int).tolist()
  assert table == [[1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]]


def _chi2_pvalue(masks, probs):
  table = sd.dropping_configs(masks.shape[1])
  index = {tuple(r): j for j, r in enumerate(table)}
  counts = np.bincount([index[tuple(r)] for r in masks], minlength=len(table))
  return stats.chisquare(counts, np.asarray(probs) * len(masks)).pvalue


@pytest.mark.parametrize("probs", [None, [0.05, 0.1, 0.15, 0.2, 0.1, 0.15, 0.25]])
def test_sampling_matches_categorical(probs):
  p = sd.config_probs(3, probs)
  masks = np.asarray(sd.sample_masks(jax.random.key(0), p, 20000))
  assert masks.shape == (20000, 3) and masks.dtype == bool
  assert masks.any(axis=1).all(), "empty configuration drawn"
  assert _chi2_pvalue(masks, p) > 1e-3
  # The test has power: the same samples are rejected under a different law.
  other = np.roll(p, 1) if probs is not None else sd.config_probs(3, [0.4, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
  assert _chi2_pvalue(masks, other) < 1e-6


def test_zero_probability_configs_never_drawn():
  p = sd.config_probs(3, [0, 0.5, 0, 0, 0, 0, 0.5])
  masks = np.asarray(sd.sample_masks(jax.random.key(3), p, 5000))
  assert {tuple(r) for r in masks.astype(int)} == {(0, 1, 0), (1, 1, 1)}


def test_full_subset_probabilities_with_empty_entry():
  p = sd.config_probs(2, [0.0, 0.5, 0.25, 0.25])
  np.testing.assert_allclose(p, [0.5, 0.25, 0.25])
  with pytest.raises(ValueError, match="empty"):
    sd.config_probs(2, [0.1, 0.4, 0.25, 0.25])


@pytest.mark.parametrize(
  "bad,match",
  [
    ([0.5, 0.5], "entries"),
    ([0.5, 0.6, -0.1], "non-negative"),
    ([0.5, 0.5, np.nan], "finite"),
    ([0.3, 0.3, 0.3], "sum to 1"),
  ],
)
def test_validation_errors(bad, match):
  with pytest.raises(ValueError, match=match):
    sd.config_probs(2, bad)


def test_alpha_exact_for_every_configuration():
  widths = (10, 64, 512)
  table = sd.dropping_configs(3)
  got = np.asarray(sd.alpha(table, widths))
  for row, a in zip(table, got):
    expected = sum(widths) / sum(k for k, on in zip(widths, row) if on)
    assert a == pytest.approx(expected, rel=1e-6)
  scales = np.asarray(sd.block_scales(table, widths))
  np.testing.assert_allclose(scales, table * got[:, None], rtol=1e-6)
  # Weighted sum of block widths is preserved: sum_i M_i K_i == sum_i K_i.
  np.testing.assert_allclose(scales @ np.asarray(widths, np.float32), sum(widths), rtol=1e-6)
  assert float(sd.alpha(np.zeros(3, bool), widths)) == 0.0


def test_balanced_scales_keep_the_expected_squared_norm_in_every_configuration():
  widths = (10, 52, 512)
  table = sd.dropping_configs(3)
  scales = np.asarray(sd.block_scales(table, widths, "balanced"))
  # Unit-variance features: E||fused||^2 = sum_i scale_i^2 K_i, the same sum K in all 7 rows.
  np.testing.assert_allclose(np.square(scales) @ np.asarray(widths, np.float64), sum(widths), rtol=1e-5)
  np.testing.assert_array_equal(scales == 0, ~table)
  # All on: each block adds the same squared norm, mean(K) = 191.3.
  np.testing.assert_allclose(np.square(scales[-1]) * widths, np.mean(widths), rtol=1e-5)
  # The paper's rule keeps the weighted SUM instead, which inflates small blocks: 57.4 for physical alone.
  assert np.asarray(sd.block_scales(table, widths, "paper"))[0, 0] == pytest.approx(574 / 10, rel=1e-6)
  with pytest.raises(ValueError, match="fusion"):
    sd.block_scales(table, widths, "sum")
