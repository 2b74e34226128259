"""Shared type aliases for mjx_racer (keys, parameter pytrees, observations, metrics)."""

from typing import Any, Mapping

import jax

PRNGKey = jax.Array
"""A JAX PRNG key (from `jax.random.key` or `jax.random.PRNGKey`)."""

Params = Any
"""A parameter pytree: nested dicts whose leaves are `jax.Array`s."""

Obs = Mapping[str, jax.Array]
"""An observation dict keyed by sensor name ("physical", "laser", "camera")."""

Metrics = dict[str, jax.Array]
"""Free-form dict of scalar metrics, keyed by name."""
