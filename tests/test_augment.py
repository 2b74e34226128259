"""Random shifts of the camera stacks (mjx_racer.learn.augment, TrainConfig.camera_shift)."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.learn import augment, replay
from mjx_racer.training import config as config_lib, presets, step


def _frames(key, b=32, t=4, h=12, w=10, c=3):
  return jax.random.randint(key, (b, t, h, w, c), 0, 256).astype(jnp.uint8)


def _shifted(frames, dy, dx):
  """frames moved by (dy, dx) with the border repeated, in NumPy: out[y, x] = in[clip(y + dy), clip(x + dx)]."""
  h, w = frames.shape[-3:-1]
  ys = np.clip(np.arange(h) + dy, 0, h - 1)
  xs = np.clip(np.arange(w) + dx, 0, w - 1)
  return frames[..., ys, :, :][..., xs, :]


def _offsets(before, after, pad):
  """Each sample's (dy, dx) that turns its whole stack `before` into `after` (None if none does)."""
  found = []
  for x, y in zip(np.asarray(before), np.asarray(after)):
    hits = [
      (dy, dx) for dy in range(-pad, pad + 1) for dx in range(-pad, pad + 1) if np.array_equal(_shifted(x, dy, dx), y)
    ]
    found.append(hits[0] if len(hits) == 1 else None)
  return found


def test_each_stack_moves_by_one_offset_within_pad_with_its_border_repeated():
  k_frames, k_shift = jax.random.split(jax.random.PRNGKey(0))
  frames = _frames(k_frames)
  out = augment.random_shift(k_shift, frames, 3)
  assert out.shape == frames.shape and out.dtype == frames.dtype
  offsets = _offsets(frames, out, 3)
  assert all(o is not None for o in offsets)  # every frame of a stack moved by the same offset
  assert len(set(offsets)) > 5  # samples draw their own offsets


def test_pad_zero_and_a_batch_without_camera_are_unchanged():
  frames = _frames(jax.random.PRNGKey(1))
  assert augment.random_shift(jax.random.PRNGKey(2), frames, 0) is frames
  batch = _batch({"laser": jnp.ones((4, 4, 19))})
  assert augment.shift_cameras(jax.random.PRNGKey(3), batch, 4) is batch


def _batch(obs, next_obs=None):
  n = next(iter(obs.values())).shape[0]
  return replay.Transition(
    obs=obs,
    action=jnp.zeros((n, 2)),
    reward=jnp.arange(n, dtype=jnp.float32),
    discount=jnp.ones(n),
    next_obs=obs if next_obs is None else next_obs,
    weight=jnp.ones(n),
  )


def test_shift_cameras_moves_s_and_s_prime_independently_and_nothing_else():
  frames = _frames(jax.random.PRNGKey(4))
  laser = jnp.ones((frames.shape[0], 4, 19))
  batch = _batch({"camera": frames, "laser": laser})
  out = augment.shift_cameras(jax.random.PRNGKey(5), batch, 2)
  now, nxt = _offsets(frames, out.obs["camera"], 2), _offsets(frames, out.next_obs["camera"], 2)
  assert None not in now and None not in nxt and now != nxt
  assert out.obs["laser"] is laser and out.reward is batch.reward and out.action is batch.action


@pytest.mark.parametrize("shift, shifted", [(0, False), (2, True)])
def test_the_update_step_learns_from_shifted_stacks_only_when_asked(shift, shifted):
  config = presets.resolve("cpu-default", camera_shift=shift)
  seen = {}

  def update(ts, batch, key):
    seen["batch"] = batch
    return ts, {}

  agent = types.SimpleNamespace(update=update, update_camera_free=update)
  frames = _frames(jax.random.PRNGKey(6))
  step.make_update_step(config, agent)(0, (_batch({"camera": frames}), jax.random.PRNGKey(7)))
  assert np.array_equal(seen["batch"].obs["camera"], frames) != shifted
  # the camera-free updates' minibatches hold no frames; they are never shifted
  step.make_update_step(config, agent, camera_free=True)(0, (_batch({"camera": frames}), jax.random.PRNGKey(7)))
  assert np.array_equal(seen["batch"].obs["camera"], frames)


@pytest.mark.parametrize(
  "overrides",
  [
    dict(camera_shift=-1),
    dict(camera_shift=17),
    dict(camera_shift=1.5),
    dict(camera_shift=4, sensors=("physical", "laser")),
  ],
)
def test_camera_shift_is_checked(overrides):
  with pytest.raises(ValueError, match="camera_shift"):
    presets.resolve("cpu-default", **overrides)


def test_camera_shift_round_trips_and_is_left_out_at_its_default():
  config = presets.resolve("cpu-default", camera_shift=4)
  assert config_lib.from_dict(config_lib.to_dict(config)) == config
  assert "camera_shift" not in config_lib.to_dict(presets.resolve("cpu-default"))
