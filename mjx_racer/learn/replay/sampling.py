"""Replay sampling: transitions rebuilt from the ring buffer, with their frame stacks and n-step returns.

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
is not stored, or does not exist); terminated ones get discount 0.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp

from mjx_racer.learn.replay.buffer import ReplayBuffer
from mjx_racer.types import Obs, PRNGKey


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


def _gather_obs(buffer: ReplayBuffer, age: jax.Array, env: jax.Array, names: tuple | None = None) -> dict:
  """Rebuilt observation dict for steps at `age` (B,) of envs `env` (B,): every stored sensor, or `names`."""
  depths = dict(buffer.stack_depths)
  obs = {}
  for name, store in buffer.frames.items():
    if names is not None and name not in names:
      continue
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
  names: tuple | None = None,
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
    names: the sensors to gather (None = all): a minibatch without the camera skips its frames.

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
  return _transitions(buffer, 1 + index // envs_per, env, pairs > 0, gamma, n_step, names)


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
  buffer: ReplayBuffer,
  age: jax.Array,
  env: jax.Array,
  any_valid: jax.Array,
  gamma: float,
  n_step: int = 1,
  names: tuple | None = None,
) -> Transition:
  """The transitions at ages (B,) >= 1 of envs (B,); weight 0 for truncated ones or when nothing is valid."""
  slot = _slot(buffer, age)
  weight = any_valid & ~buffer.truncation[slot, env]
  reward, discount, horizon = _n_step(buffer, age, env, gamma, n_step)
  return Transition(
    obs=_gather_obs(buffer, age, env, names),
    action=buffer.action[slot, env],
    reward=reward,
    discount=discount.astype(jnp.float32),
    next_obs=_gather_obs(buffer, age - jnp.maximum(horizon, 1), env, names),
    weight=weight.astype(jnp.float32),
  )
