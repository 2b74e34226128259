"""Sensor Dropout (paper section 4): dropping configurations, sampling, rescaling.

A dropping configuration c_j is an (M,) on/off vector over the sensor blocks. The
N = 2^M - 1 non-empty configurations form a static NumPy table in binary order:
row j - 1 (j = 1 .. N) switches sensor i on iff bit i of j is set, with sensors in
canonical order. For M = 3 ("physical", "laser", "camera") the rows are

  0: physical            3: camera
  1: laser               4: physical + camera
  2: physical + laser    5: laser + camera
                         6: all sensors (always the LAST row)

The configuration itself is the random variable: it is drawn from an N-state
categorical P (uniform by default), so the empty configuration c_0 never occurs.
The rescaling ratio is alpha_c = sum_i K_i / sum_i delta_c^(i) K_i.

Two fusion rules turn a mask into per-block multipliers (FUSIONS):
- "paper": alpha_c * delta_c^(i), the paper's. It keeps the SUM of the fused features
  constant, which suits non-negative activations; on zero-mean blocks it scales their
  magnitude instead (alpha is 57.4 for a 10-wide block beside 52 and 512 others).
- "balanced": the blocks are unit-variance features (batch-normalised); block i is
  weighted by sqrt(Kbar / K_i), Kbar = sum_i K_i / M, so that every block adds the same
  expected squared norm Kbar, and the blocks that are on are scaled by sqrt(M / m_c),
  m_c of them on. The fused state's expected squared norm is then sum_i K_i in every
  configuration: the first layer sees inputs of one scale whichever sensors work.
"""

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.types import PRNGKey


def dropping_configs(num_sensors: int) -> np.ndarray:
  """All non-empty dropping configurations.

  Args:
    num_sensors: M >= 1.

  Returns:
    (2^M - 1, M) bool NumPy table in the binary order of the module docstring.
  """
  if int(num_sensors) < 1:
    raise ValueError(f"num_sensors must be >= 1, got {num_sensors}")
  j = np.arange(1, 2**num_sensors)[:, None]
  return ((j >> np.arange(num_sensors)[None, :]) & 1).astype(bool)


def config_probs(num_sensors: int, probs: Sequence[float] | None = None) -> np.ndarray:
  """Validated categorical over the N non-empty configurations.

  Args:
    num_sensors: M.
    probs: None for uniform; else N = 2^M - 1 probabilities in the table order,
      or 2^M probabilities over ALL subsets in binary order (entry 0 is the empty
      set, which must have zero mass and is then dropped).

  Returns:
    (N,) float64 NumPy probabilities summing to 1.
  """
  n = 2 ** int(num_sensors) - 1
  if probs is None:
    return np.full(n, 1.0 / n)
  p = np.asarray(probs, dtype=np.float64)
  if p.ndim != 1 or p.shape[0] not in (n, n + 1):
    raise ValueError(
      f"dropout_probs must have {n} entries (non-empty configurations) or {n + 1} "
      f"(all subsets, empty first) for {num_sensors} sensors, got shape {p.shape}"
    )
  if not np.all(np.isfinite(p)):
    raise ValueError(f"dropout_probs must be finite, got {p.tolist()}")
  if np.any(p < 0):
    raise ValueError(f"dropout_probs must be non-negative, got {p.tolist()}")
  if abs(p.sum() - 1.0) > 1e-6:
    raise ValueError(f"dropout_probs must sum to 1 within 1e-6, sum is {p.sum()!r}")
  if p.shape[0] == n + 1:
    if p[0] > 0:
      raise ValueError(
        f"dropout_probs puts mass {p[0]} on the empty configuration (all sensors off); "
        "Sensor Dropout never drops every sensor, give it probability 0"
      )
    p = p[1:]
  return p


def subset_name(mask: Sequence[bool], sensors: Sequence[str]) -> str:
  """'physical+laser+camera'-style name of the sensors a mask keeps on (canonical order)."""
  return "+".join(s for s, on in zip(sensors, mask) if on)


def sample_config_indices(key: PRNGKey, probs: jax.Array, batch: int) -> jax.Array:
  """Draws configuration indices (rows of `dropping_configs`).

  Args:
    key: PRNG key.
    probs: (N,) configuration probabilities (from `config_probs`).
    batch: B (Python int).

  Returns:
    (B,) int32 indices in [0, N).
  """
  logits = jnp.log(jnp.asarray(probs, jnp.float32))
  return jax.random.categorical(key, logits, shape=(batch,)).astype(jnp.int32)


def restrict_probs(probs: np.ndarray, allowed: Sequence[bool]) -> np.ndarray:
  """The categorical `probs` conditioned on configurations that use only `allowed` sensors.

  Args:
    probs: (N,) configuration probabilities, N = 2^M - 1.
    allowed: (M,) bools, False for a sensor that no configuration may use.

  Returns:
    (N,) float64 probabilities summing to 1, zero wherever a disallowed sensor is on.
  """
  p = np.asarray(probs, np.float64)
  table = dropping_configs(int(np.log2(p.shape[0] + 1)))
  keep = ~np.any(table & ~np.asarray(allowed, bool)[None, :], axis=1)
  if not np.sum(p * keep) > 0:
    raise ValueError(f"no configuration with only the allowed sensors {list(allowed)} has probability > 0")
  return p * keep / np.sum(p * keep)


def sample_masks(key: PRNGKey, probs: jax.Array, batch: int) -> jax.Array:
  """Draws one dropping configuration per sample.

  Args:
    key: PRNG key.
    probs: (N,) configuration probabilities, N = 2^M - 1.
    batch: B (Python int).

  Returns:
    (B, M) bool masks, True = sensor on; never all False.
  """
  n = int(np.shape(probs)[0])
  num_sensors = int(np.log2(n + 1))
  if 2**num_sensors - 1 != n:
    raise ValueError(f"probs must have 2^M - 1 entries, got {n}")
  table = jnp.asarray(dropping_configs(num_sensors))
  return table[sample_config_indices(key, probs, batch)]


def alpha(mask: jax.Array, widths: Sequence[int]) -> jax.Array:
  """Rescaling ratio alpha_c = sum_i K_i / sum_i delta_i K_i (section 4).

  Args:
    mask: (..., M) bool or float on/off indicators.
    widths: the M feature widths K_i (Python ints).

  Returns:
    (...,) float32 ratio; 0 where every sensor is off (nothing to rescale).
  """
  k = jnp.asarray(widths, jnp.float32)
  on = jnp.sum(jnp.asarray(mask, jnp.float32) * k, axis=-1)
  return jnp.where(on > 0, jnp.sum(k) / jnp.where(on > 0, on, 1.0), 0.0)


FUSIONS = ("paper", "balanced")
"""The fusion rules of `block_scales` (module docstring)."""


def block_scales(mask: jax.Array, widths: Sequence[int], fusion: str = "paper") -> jax.Array:
  """Multipliers of each sensor block under a fusion rule.

  Args:
    mask: (..., M) on/off indicators.
    widths: the M feature widths K_i.
    fusion: "paper" (the augmented mask alpha_c * delta_c^(i)) or "balanced"
      (delta_c^(i) * sqrt(Kbar / K_i) * sqrt(M / m_c)); see the module docstring.

  Returns:
    (..., M) float32 multipliers for each sensor block.
  """
  on = jnp.asarray(mask, jnp.float32)
  if fusion == "paper":
    return on * alpha(mask, widths)[..., None]
  if fusion != "balanced":
    raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
  k = np.asarray(widths, np.float64)
  weight = jnp.asarray(np.sqrt(k.mean() / k), jnp.float32)  # (M,) static
  count = jnp.sum(on, axis=-1, keepdims=True)
  return on * weight * jnp.sqrt(len(k) / jnp.maximum(count, 1.0))


def all_on(batch: int, num_sensors: int) -> jax.Array:
  """The full-sensor mask, (B, M) bool of True."""
  return jnp.ones((batch, num_sensors), bool)
