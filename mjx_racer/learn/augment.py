"""Random shifts of the camera stacks in a minibatch (DrQ, Kostrikov et al. 2021).

Each sample's stack moves by its own integer offset, its border pixels repeated; the frames of a
stack move together, so that the motion between them is kept. It regularises the camera encoder
when every transition is sampled many times (many updates per env step).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjx_racer.learn.replay import Transition
from mjx_racer.types import PRNGKey


def random_shift(key: PRNGKey, frames: jax.Array, pad: int) -> jax.Array:
  """frames (B, T, H, W, C) with each sample's T frames moved by one (dy, dx) in [-pad, pad]^2.

  The image is padded by `pad` pixels that repeat its border, then cropped back to H x W at a
  random corner; pad 0 returns frames unchanged.
  """
  if pad == 0:
    return frames
  b, _, h, w, _ = frames.shape
  offsets = jax.random.randint(key, (b, 2), 0, 2 * pad + 1) - pad
  rows = jnp.clip(jnp.arange(h)[None, :] + offsets[:, :1], 0, h - 1)  # (B, H)
  cols = jnp.clip(jnp.arange(w)[None, :] + offsets[:, 1:], 0, w - 1)  # (B, W)
  moved = jnp.take_along_axis(frames, rows[:, None, :, None, None], axis=2)
  return jnp.take_along_axis(moved, cols[:, None, None, :, None], axis=3)


def shift_cameras(key: PRNGKey, batch: Transition, pad: int) -> Transition:
  """The batch with the camera stacks of s and s' shifted independently (random_shift); a batch
  without the camera comes back unchanged."""
  if "camera" not in batch.obs:
    return batch
  k_obs, k_next = jax.random.split(key)
  obs = dict(batch.obs, camera=random_shift(k_obs, batch.obs["camera"], pad))
  next_obs = dict(batch.next_obs, camera=random_shift(k_next, batch.next_obs["camera"], pad))
  return dataclasses.replace(batch, obs=obs, next_obs=next_obs)
