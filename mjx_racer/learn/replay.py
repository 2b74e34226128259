"""On-device replay ring buffer that stores every frame once and rebuilds stacks.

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

Transition t is (obs_t, a_t, r_t, obs_{t+1}) with obs_{t+1} the next stored step of
the same env; with n-step returns (n_step > 1) it is (obs_t, a_t, sum_k gamma^k r_{t+k},
obs_{t+m}) with m <= n cut at the episode's end, at a truncation and at the newest step.
Stacked sensors (laser, camera) are rebuilt at sample time: row k is
the frame at t-k. A walk back that reaches the episode's first step continues into
that reset's own older rows (the env's start history: at a moving start, the frames
of the last control steps along the start velocity), which `insert` keeps for the
newest `history_slots` episodes of each env; with history_slots 0, or once an
episode's rows are overwritten, the first frame is repeated instead (what the env
emits at a standing start). A walk back that reaches the oldest stored step repeats
that step's frame. Either way the observations the env emitted are reproduced.

Sampling is uniform over steps that have a successor (age >= 1) and whose stack
predecessors are still stored (ages <= capacity - 4 once the ring has wrapped).
`stratified_sample` (the training loop's) draws from the same range with a fixed
number of samples per group of envs, so that devices holding slices of the envs
each draw their own share of one minibatch.
Weights: truncated and discarded transitions get weight 0 (their true final frame
is not stored, or does not exist); terminated ones get discount 0. A discarded
step still stores obs_t, the finite successor of the step before it.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.sim import spec
from mjx_racer.sim.spec import STACKED_SENSORS
from mjx_racer.types import Obs, PRNGKey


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
class Transition:
  """A batch of B transitions as consumed by the agents.

  Attributes:
    obs: observation dict with leading batch dim B (stacks rebuilt).
    action: (B, 2) action taken.
    reward: (B,) reward.
    discount: (B,) 0 at termination, gamma otherwise.
    next_obs: observation dict of the successor state, leading dim B.
    weight: (B,) 0 to ignore the sample in the loss, 1 otherwise.
  """

  obs: Obs
  action: jax.Array
  reward: jax.Array
  discount: jax.Array
  next_obs: Obs
  weight: jax.Array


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


def num_sampleable(buffer: ReplayBuffer) -> jax.Array:
  """Number of (step, env) pairs sample() draws from; () int32, 0 = cannot sample."""
  return _max_age(buffer) * buffer.reward.shape[1]


def _max_age(buffer: ReplayBuffer) -> jax.Array:
  """Oldest sampleable age: all stored steps before wrap, else capacity - 4."""
  capacity = buffer.reward.shape[0]
  max_depth = max([d for _, d in buffer.stack_depths], default=1)
  wrapped_max = capacity - max_depth
  return jnp.maximum(jnp.where(buffer.count <= capacity, buffer.count - 1, wrapped_max), 0)


def _stack_ages(buffer: ReplayBuffer, age: jax.Array, env: jax.Array, depth: int) -> tuple:
  """(ages, back) (B, depth) of the stack whose newest frame is at `age`.

  Row k is the stored frame at ages[:, k] where back[:, k] == 0; where back[:, k] = j > 0 the
  walk back passed the episode's first step (at ages[:, k]) and row k is that reset's row j.
  """
  capacity = buffer.reward.shape[0]
  oldest = jnp.minimum(buffer.count, capacity) - 1
  ages, backs = [age], [jnp.zeros_like(age)]
  at_first, at_oldest = jnp.zeros_like(age, dtype=bool), jnp.zeros_like(age, dtype=bool)
  for k in range(1, depth):
    prev = ages[-1]
    at_first = at_first | (~at_oldest & buffer.is_first[_slot(buffer, prev), env])
    at_oldest = at_oldest | (~at_first & (age + k > oldest))
    ages.append(jnp.where(at_first | at_oldest, prev, age + k))
    backs.append(jnp.where(at_first, backs[-1] + 1, 0))
  return jnp.stack(ages, axis=1), jnp.stack(backs, axis=1)


def _stack(buffer: ReplayBuffer, name: str, age: jax.Array, env: jax.Array, depth: int) -> jax.Array:
  """The rebuilt stack (B, depth, *frame) of sensor `name`."""
  ages, back = _stack_ages(buffer, age, env, depth)
  slots, envs = _slot(buffer, ages), env[:, None]
  stored = buffer.frames[name][slots, envs]  # (B, depth, *frame)
  if name not in buffer.history:
    return stored
  history = buffer.history[name]
  episode = buffer.episode[slots, envs]  # (B, depth): the first step's episode where back > 0
  current = buffer.episode[_slot(buffer, jnp.zeros_like(env)), env][:, None]  # each env's newest episode
  kept = current - episode < history.shape[0]  # its rows not yet overwritten
  rows = history[episode % history.shape[0], envs, jnp.maximum(back - 1, 0)]
  use = ((back > 0) & kept).reshape(back.shape + (1,) * (stored.ndim - 2))
  return jnp.where(use, rows, stored)


def _slot(buffer: ReplayBuffer, age: jax.Array) -> jax.Array:
  """Slot index of the step `age` inserts ago (age 0 = newest)."""
  capacity = buffer.reward.shape[0]
  return (buffer.insert_pos - 1 - age) % capacity


def _gather_obs(buffer: ReplayBuffer, age: jax.Array, env: jax.Array) -> dict:
  """Rebuilt observation dict for steps at `age` (B,) of envs `env` (B,)."""
  depths = dict(buffer.stack_depths)
  obs = {}
  for name, store in buffer.frames.items():
    if name in depths:
      obs[name] = _stack(buffer, name, age, env, depths[name])  # (B, depth, *frame)
    else:
      obs[name] = store[_slot(buffer, age), env]
  return obs


def sample(buffer: ReplayBuffer, key: PRNGKey, batch_size: int, gamma: float = 0.99, n_step: int = 1) -> Transition:
  """Samples transitions uniformly (with replacement) from the valid range.

  Args:
    buffer: the ring buffer.
    key: PRNG key.
    batch_size: B (Python int).
    gamma: discount factor put in `discount` for non-terminal transitions.
    n_step: n of the n-step returns (1 = the one-step transitions; see _n_step).

  Returns:
    Transition with leading dim B. If nothing can be sampled yet (fewer than 2
    stored steps) every weight is 0.
  """
  num_envs = buffer.reward.shape[1]
  total = num_sampleable(buffer)
  index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(total, 1))
  return _transitions(buffer, 1 + index // num_envs, index % num_envs, total > 0, gamma, n_step)


def num_strata(batch_size: int, num_envs: int) -> int:
  """S = gcd(B, E): the strata of `stratified_sample` (E/S consecutive envs, B/S samples each)."""
  return math.gcd(int(batch_size), int(num_envs))


def stratified_sample(
  buffer: ReplayBuffer,
  key: PRNGKey,
  batch_size: int,
  gamma: float = 0.99,
  shard: int | jax.Array = 0,
  num_shards: int = 1,
  n_step: int = 1,
) -> Transition:
  """Samples a minibatch stratified over envs; a device holding a slice of the envs draws its share.

  The E envs form S = num_strata(B, E) strata of E/S consecutive envs; stratum s
  gives samples s*B/S ... (s+1)*B/S - 1, each uniform (with replacement) over the
  stratum's sampleable (age, env) pairs. The strata are equal, so every pair is
  as likely to be drawn as with `sample`; only the count per stratum is fixed.
  With num_shards > 1 the buffer holds shard `shard` of the envs (E/num_shards
  consecutive envs) and the result is that shard's B/num_shards slice of the
  minibatch the whole buffer gives for the same key: the same transitions in
  the same order, whatever num_shards (which must divide S).

  Args:
    buffer: the ring buffer, or one shard of it (E/num_shards envs).
    key: PRNG key, the same on every shard.
    batch_size: B of the whole minibatch (Python int).
    gamma: discount factor put in `discount` for non-terminal transitions.
    shard: index of this shard (traced inside shard_map: lax.axis_index).
    num_shards: number of shards the envs are split into (Python int).
    n_step: n of the n-step returns (see `sample`).

  Returns:
    Transition with leading dim B/num_shards; every weight is 0 while nothing can be sampled.
  """
  num_envs = buffer.reward.shape[1] * num_shards
  strata = num_strata(batch_size, num_envs)
  if strata % num_shards:
    raise ValueError(f"num_shards {num_shards} must divide both batch_size {batch_size} and num_envs {num_envs}")
  envs_per, samples_per, share = num_envs // strata, batch_size // strata, batch_size // num_shards
  pairs = _max_age(buffer) * envs_per  # sampleable pairs of one stratum
  index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(pairs, 1))
  index = jax.lax.dynamic_slice_in_dim(index, shard * share, share)
  env = (jnp.arange(share) // samples_per) * envs_per + index % envs_per  # local env of each sample
  return _transitions(buffer, 1 + index // envs_per, env, pairs > 0, gamma, n_step)


def _n_step(buffer: ReplayBuffer, age: jax.Array, env: jax.Array, gamma: float, n_step: int):
  """(reward, discount, horizon m) of the m-step returns from steps at `age` (B,) of envs `env`.

  reward = sum_{k<m} gamma^k r_{t+k}; discount = gamma^m, or 0 when step t+m-1 ended the episode.
  m <= n_step stops early at the episode's end (that step included: no bootstrap), before a
  step cut by the time limit or discarded (its successor is not stored; we bootstrap from its
  own observation instead), and at the newest stored step (whose successor is not stored yet).
  """
  reward = jnp.zeros(age.shape, jnp.float32)
  scale = jnp.ones(age.shape, jnp.float32)
  horizon = jnp.zeros(age.shape, jnp.int32)
  open_ = jnp.ones(age.shape, bool)  # the window can still grow
  terminal = jnp.zeros(age.shape, bool)
  for k in range(n_step):
    slot = _slot(buffer, age - k)
    take = open_ & (age - k >= 1)
    if k > 0:
      take = take & ~buffer.truncation[slot, env]
    done = buffer.done[slot, env]
    reward = reward + jnp.where(take, scale * buffer.reward[slot, env], 0.0)
    scale = jnp.where(take, scale * gamma, scale)
    horizon = horizon + take.astype(jnp.int32)
    terminal = terminal | (take & done)
    open_ = take & ~done
  return reward, jnp.where(terminal, 0.0, scale), horizon


def _transitions(
  buffer: ReplayBuffer, age: jax.Array, env: jax.Array, any_valid: jax.Array, gamma: float, n_step: int = 1
) -> Transition:
  """The transitions at ages (B,) >= 1 of envs (B,); weight 0 for truncated ones or when nothing is valid."""
  slot = _slot(buffer, age)
  weight = any_valid & ~buffer.truncation[slot, env]
  reward, discount, horizon = _n_step(buffer, age, env, gamma, n_step)
  return Transition(
    obs=_gather_obs(buffer, age, env),
    action=buffer.action[slot, env],
    reward=reward,
    discount=discount.astype(jnp.float32),
    next_obs=_gather_obs(buffer, age - jnp.maximum(horizon, 1), env),
    weight=weight.astype(jnp.float32),
  )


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
