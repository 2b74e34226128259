"""On-device replay ring buffer: its layout, `init` and `insert`, each frame stored once.

Layout: every leaf is (capacity, num_envs, ...). All envs insert together at each
vectorized env step, so one insert pointer is shared. A stored step t holds

  obs_t     the NEWEST frame of each sensor only: physical (10,), laser row 0
            (19,), camera index 0 (64, 64, 3) uint8 -- each leaf keeps its dtype;
  action_t  the action taken at obs_t;
  reward_t  the reward for that action;
  done_t    True when the action terminated the episode (no bootstrap);
  truncation_t  True when the episode was cut by the time limit after that action,
                or when the training loop discarded the transition (its physics
                turned non-finite): either way it is never learned from;
  is_first_t    True when obs_t is the first observation of an episode.

A discarded step still stores obs_t, the finite successor of the step before it.
For envs whose resets fill the stacks with a start history, `insert` also keeps the
older rows of each reset's stacks for the newest `history_slots` episodes of each env.
Stacks and transitions are rebuilt from this when sampling (replay.sampling).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.sim import spec
from mjx_racer.sim.spec import STACKED_SENSORS
from mjx_racer.types import Obs


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepData:
  """What the training loop inserts after one vectorized env step (E envs).

  Attributes:
    obs: env observation dict the action was taken at, batched over envs, exactly
      as the env emits it: physical (E, 10), laser (E, 4, 19), camera
      (E, 4, 64, 64, 3) uint8. Only the newest frame of stacked sensors is kept.
    action: (E, 2) action applied at `obs`.
    reward: (E,) reward received for `action`.
    done: (E,) bool, the step terminated the episode.
    truncation: (E,) bool, the step ended the episode by time limit.
    is_first: (E,) bool, `obs` is the first observation of its episode.
    discard: (E,) bool or None, the transition must never be learned from (a
      non-finite step); stored like a truncation, with `reward` written as 0.
  """

  obs: Obs
  action: jax.Array
  reward: jax.Array
  done: jax.Array
  truncation: jax.Array
  is_first: jax.Array
  discard: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReplayBuffer:
  """Ring buffer state; every data leaf is (capacity, num_envs, ...).

  Attributes:
    frames: newest frame per sensor, e.g. camera (C, E, 64, 64, 3) uint8.
    action: (C, E, A) float32.
    reward: (C, E) float32.
    done: (C, E) bool.
    truncation: (C, E) bool.
    is_first: (C, E) bool.
    insert_pos: () int32 slot the next insert writes to.
    count: () int32 total number of inserts so far (not capped).
    history: the older rows of each episode's first observation per stacked sensor, in
      history_slots slots per env, e.g. camera (H, E, 3, 64, 64, 3) uint8; {} when H = 0.
    episode: (C, E) int32 index of the episode of each stored step, counted per env (the newest
      step's is the env's current episode).
    stack_depths: static ((sensor, depth), ...) for stacked sensors.
  """

  frames: dict
  action: jax.Array
  reward: jax.Array
  done: jax.Array
  truncation: jax.Array
  is_first: jax.Array
  insert_pos: jax.Array
  count: jax.Array
  history: dict
  episode: jax.Array
  stack_depths: tuple = dataclasses.field(metadata=dict(static=True))


def init(
  capacity: int, num_envs: int, example_obs: Obs, action_size: int = spec.ACTION_SIZE, history_slots: int = 0
) -> ReplayBuffer:
  """Creates an empty buffer.

  Args:
    capacity: steps stored per env (Python int, >= 5).
    num_envs: number of envs inserting each step (Python int, >= 1).
    example_obs: ONE unbatched obs dict (only shapes and dtypes are used), e.g.
      physical (10,), laser (4, 19), camera (4, 64, 64, 3) uint8.
    action_size: action dimension.
    history_slots: H, the episodes per env whose first observation's older rows are
      kept (for envs whose resets fill the stacks with a start history); 0 = none.

  Returns:
    An empty ReplayBuffer.
  """
  if int(capacity) < 5:
    raise ValueError(f"capacity must be >= 5 (stack of 4 plus a successor), got {capacity}")
  if int(num_envs) < 1:
    raise ValueError(f"num_envs must be >= 1, got {num_envs}")
  if int(history_slots) < 0:
    raise ValueError(f"history_slots must be >= 0, got {history_slots}")
  if not example_obs:
    raise ValueError("example_obs must contain at least one sensor")
  frames, depths, history = {}, [], {}
  for name, value in example_obs.items():
    shape, dtype = np.shape(value), jnp.asarray(value).dtype
    if name in STACKED_SENSORS:
      depths.append((name, int(shape[0])))
      if history_slots and shape[0] > 1:
        history[name] = jnp.zeros((int(history_slots), num_envs, shape[0] - 1) + tuple(shape[1:]), dtype)
      shape = shape[1:]
    frames[name] = jnp.zeros((capacity, num_envs) + tuple(shape), dtype)
  cn = (capacity, num_envs)
  return ReplayBuffer(
    frames=frames,
    action=jnp.zeros(cn + (action_size,), jnp.float32),
    reward=jnp.zeros(cn, jnp.float32),
    done=jnp.zeros(cn, bool),
    truncation=jnp.zeros(cn, bool),
    is_first=jnp.zeros(cn, bool),
    insert_pos=jnp.zeros((), jnp.int32),
    count=jnp.zeros((), jnp.int32),
    history=history,
    episode=jnp.zeros(cn, jnp.int32),
    stack_depths=tuple(depths),
  )


def insert(buffer: ReplayBuffer, step: StepData) -> ReplayBuffer:
  """Writes one vectorized env step at the insert pointer (overwriting the oldest).

  Args:
    buffer: the ring buffer.
    step: StepData for all E envs (leading dim E on every leaf).

  Returns:
    The buffer with the step written and the pointer advanced.
  """
  depths = dict(buffer.stack_depths)
  pos = buffer.insert_pos

  def write(store, value):
    return store.at[pos].set(jnp.asarray(value).astype(store.dtype))

  frames = {}
  for name, store in buffer.frames.items():
    value = jnp.asarray(step.obs[name])
    if value.dtype != store.dtype:
      raise ValueError(f"obs[{name!r}] has dtype {value.dtype}, the buffer stores {store.dtype}")
    frames[name] = write(store, value[:, 0] if name in depths else value)
  capacity = buffer.reward.shape[0]
  discard = jnp.zeros(jnp.shape(step.reward), bool) if step.discard is None else jnp.asarray(step.discard, bool)
  first = jnp.asarray(step.is_first, bool)
  episode = buffer.episode[(pos - 1) % capacity] + first.astype(jnp.int32)  # the previous step's, or the next
  return dataclasses.replace(
    buffer,
    frames=frames,
    history=_insert_history(buffer.history, step.obs, first, episode),
    episode=write(buffer.episode, episode),
    action=write(buffer.action, jnp.where(discard[:, None], 0.0, step.action)),
    reward=write(buffer.reward, jnp.where(discard, 0.0, step.reward)),
    done=write(buffer.done, jnp.asarray(step.done, bool) & ~discard),
    truncation=write(buffer.truncation, jnp.asarray(step.truncation, bool) | discard),
    is_first=write(buffer.is_first, step.is_first),
    insert_pos=(pos + 1) % capacity,
    count=buffer.count + 1,
  )


def _insert_history(history: dict, obs: Obs, first: jax.Array, episode: jax.Array) -> dict:
  """Keeps the older rows of the stacks of envs whose episode starts now, in slot episode % H."""
  out = {}
  for name, store in history.items():
    env = jnp.arange(first.shape[0])
    slot = episode % store.shape[0]
    keep = first.reshape(first.shape + (1,) * (store.ndim - 2))
    out[name] = store.at[slot, env].set(jnp.where(keep, jnp.asarray(obs[name])[:, 1:], store[slot, env]))
  return out


def bytes_per_transition(buffer: ReplayBuffer) -> int:
  """Bytes stored per (step, env) entry, summed over all data leaves, the start histories
  spread over the steps (Python int)."""
  leaves = jax.tree_util.tree_leaves(
    (buffer.frames, buffer.action, buffer.reward, buffer.done, buffer.truncation, buffer.is_first, buffer.episode)
  )
  per_step = sum(math.prod(x.shape[2:]) * x.dtype.itemsize for x in leaves)
  capacity = buffer.reward.shape[0]
  history = sum(x.shape[0] * math.prod(x.shape[2:]) * x.dtype.itemsize for x in buffer.history.values())
  return per_step + math.ceil(history / capacity)
