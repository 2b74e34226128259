"""The jitted training step and chunk of one seed: act, store, sample, update.

  train_chunk: lax.scan of chunk_steps train_step's
    train_step: one vectorized step of all N envs
      make_draws: OU increment, warm-up actions, reset keys, masks of all N envs
      env_step (shard_map: each device its N/D envs and its slice of the replay ring):
        a = act_batch(params, obs, mask) + noise_scale(t) * OU   (uniform random during warmup)
        env.step (vmapped) -> replay.insert -> episode stats
        auto-reset of finished envs (fresh random-start state, new mask, OU zeroed)
        its B/D share of each of the U minibatches (replay.stratified_sample)
      U x update_step: agent.update on the whole minibatch       (after warmup)

Faults: an env step whose physics (or reward, or float observation) is non-finite
ends that env's episode only (it is reset) and is stored as discarded, so it is
never learned from; `nonfinite_steps` counts them in metrics.csv.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State
from jax.sharding import NamedSharding, PartitionSpec as P

from mjx_racer.learn import augment, exploration, replay
from mjx_racer.learn.agents import TrainState
from mjx_racer.training.acting import StepDraws, exploration_action, make_draws
from mjx_racer.training.carry import Carry
from mjx_racer.training.sharding import AXIS, Layout


def _where_done(done: jax.Array, new, old):
  """Per-env select over a pytree: leaves of `new` where done (N,), else `old`."""

  def pick(a, b):
    return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

  return jax.tree_util.tree_map(pick, new, old)


def _nonfinite_step(state: State) -> jax.Array:
  """(N,) bool: the env's physics turned non-finite this step, or its reward or float obs did."""
  bad = (state.metrics["nonfinite"] > 0) | ~jnp.isfinite(state.reward)
  for x in jax.tree_util.tree_leaves(state.obs):
    if jnp.issubdtype(x.dtype, jnp.floating):
      bad = bad | ~jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)
  return bad


def _all_finite(tree) -> jax.Array:
  """() bool: every float leaf of `tree` is finite."""
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def make_transition(config, agent, env) -> Callable:
  """One vectorized step of the envs alone: (Carry, StepDraws, t) -> (Carry with every env field
  advanced (the buffer untouched), the step's replay.StepData, per-env (reward, done, non-finite)).
  The Carry's train_state is read (the acting policy), not changed."""

  def transition(carry: Carry, draws: StepDraws, t):
    policy = agent.act_batch(carry.train_state, carry.env_state.obs, carry.mask)
    action = exploration_action(policy, draws, t * config.num_envs >= config.warmup_steps)
    state = jax.vmap(env.step)(carry.env_state, action)
    bad = _nonfinite_step(state)
    done = (state.done > 0) | bad
    reward = jnp.where(bad, 0.0, state.reward)
    data = replay.StepData(
      obs=carry.env_state.obs,
      action=action,
      reward=reward,
      done=state.info["termination"] > 0,
      truncation=state.info["truncation"] > 0,
      is_first=carry.is_first,
      discard=bad,
    )
    ret = carry.episode_return + reward

    def reset_done(s):
      return _where_done(done, jax.vmap(env.reset)(draws.reset_keys), s)

    env_state = jax.lax.cond(jnp.any(done), reset_done, lambda s: s, state)
    carry = dataclasses.replace(
      carry,
      env_state=env_state,
      ou=exploration.ou_reset(draws.ou, done),
      mask=jnp.where(done[:, None], draws.masks, carry.mask),
      is_first=done,
      episode_return=jnp.where(done, 0.0, ret),
      last_return=jnp.where(done, ret, carry.last_return),
      last_laps=jnp.where(done, state.metrics["laps"], carry.last_laps),
      last_progress=jnp.where(done, state.metrics["progress"], carry.last_progress),
      episodes=carry.episodes + done.astype(jnp.int32),
    )
    return carry, data, (reward, done, bad)

  return transition


def camera_free_sensors(config) -> tuple:
  """The sensors a camera-free minibatch holds: the run's, less the camera."""
  return tuple(s for s in config.sensors if s != "camera")


def sample_batches(
  config, buffer: replay.ReplayBuffer, sample_keys: jax.Array, shard, num_shards: int, camera_free: bool = False
):
  """Minibatch shares (K, B/D, ...) of device `shard` of D (replay.stratified_sample), one per key:
  of batch_size with every sensor, or of camera_free_batch_size without the camera frames."""
  size = config.camera_free_batch_size if camera_free else config.batch_size
  names = camera_free_sensors(config) if camera_free else None
  return jax.vmap(
    lambda k: replay.stratified_sample(buffer, k, size, config.gamma, shard, num_shards, config.n_step, names)
  )(sample_keys)


def sample_all(config, buffer: replay.ReplayBuffer, sample_keys: jax.Array, shard, num_shards: int) -> tuple:
  """(U minibatch shares, C camera-free ones or None) for sample keys (U + C, 2): what run_updates takes."""
  u = config.updates_per_step
  free = None
  if config.camera_free_updates:
    free = sample_batches(config, buffer, sample_keys[u:], shard, num_shards, camera_free=True)
  return sample_batches(config, buffer, sample_keys[:u], shard, num_shards), free


def make_env_step(config, agent, env, num_shards: int) -> Callable:
  """The per-device part of a train step, run inside shard_map on a device's N/D envs and replay slice.

  (Carry, StepDraws, t, sample keys (U + C, 2)) -> (Carry, minibatch shares ((U, B/D, ...), camera-free
  (C, B'/D, ...) or None), per-env (reward, done, non-finite) (N/D,)); the Carry's train_state is read,
  not changed.
  """
  transition = make_transition(config, agent, env)

  def env_step(carry: Carry, draws: StepDraws, t, sample_keys):
    carry, data, out = transition(carry, draws, t)
    carry = dataclasses.replace(carry, buffer=replay.insert(carry.buffer, data))
    batches = sample_all(config, carry.buffer, sample_keys, jax.lax.axis_index(AXIS), num_shards)
    return carry, batches, out

  return env_step


def make_collect(config, agent, env, layout: Layout, steps: int) -> Callable:
  """carry -> carry of one seed: every env starts a fresh training episode under a configuration
  drawn from P, and the envs act `steps` vectorized steps with the carry's policy at the end of
  the exploration noise, each step stored in the replay ring, without learning. A distillation
  round after it teaches the states that the sub-policies themselves reach (TrainConfig.distill_rounds)."""
  mesh, env_spec = layout.mesh, P(AXIS)
  transition = make_transition(config, agent, env)
  late = max(config.noise_decay_steps, config.warmup_steps) // config.num_envs + 1  # past warm-up and decay

  def restart(carry: Carry, reset_keys, masks):
    zeros = jnp.zeros_like(carry.episode_return)
    return dataclasses.replace(
      carry,
      env_state=jax.vmap(env.reset)(reset_keys),
      ou=jnp.zeros_like(carry.ou),
      mask=masks,
      is_first=jnp.ones_like(carry.is_first),
      episode_return=zeros,
    )

  def store(carry: Carry, draws: StepDraws):
    carry, data, _ = transition(carry, draws, late)
    return dataclasses.replace(carry, buffer=replay.insert(carry.buffer, data))

  sharded = dict(mesh=mesh, out_specs=layout.specs, check_vma=False)
  restart = jax.shard_map(restart, in_specs=(layout.specs, env_spec, env_spec), **sharded)
  store = jax.shard_map(store, in_specs=(layout.specs, env_spec), **sharded)
  split_envs = NamedSharding(mesh, env_spec)

  def draw(carry: Carry):
    key, key_draws = jax.random.split(carry.key)
    return key, jax.lax.with_sharding_constraint(make_draws(config, carry.ou, late, key_draws), split_envs)

  def collect_step(carry: Carry, _):
    key, draws = draw(carry)
    return dataclasses.replace(store(carry, draws), key=key), None

  def collect(carry: Carry) -> Carry:
    key, draws = draw(carry)
    carry = dataclasses.replace(restart(carry, draws.reset_keys, draws.masks), key=key)
    return jax.lax.scan(collect_step, carry, None, length=steps)[0]

  return collect


def make_update_step(config, agent, camera_free: bool = False) -> Callable:
  """The gradient-update scan body: (TrainState, (minibatch (B, ...), key)) -> (TrainState, metrics);
  with config.camera_shift, the full updates' camera stacks are shifted first (augment.shift_cameras)."""

  def update_step(train_state, batch_key):
    batch, key = batch_key
    if config.camera_shift and not camera_free:
      key, shift_key = jax.random.split(key)
      batch = augment.shift_cameras(shift_key, batch, config.camera_shift)
    train_state, metrics = (agent.update_camera_free if camera_free else agent.update)(train_state, batch, key)
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items() if k != "best_config"}
    return train_state, metrics

  return update_step


def run_updates(config, agent, train_state, batches, keys, learning):
  """The U updates on batches (U, B, ...), then the C camera-free ones on batches[1] (C, B', ...), when
  learning (lax.cond), else the state unchanged and zero metrics. `batches` = (main, camera-free or
  None); the metrics are the main updates' means."""
  update_step = make_update_step(config, agent)
  free_step = make_update_step(config, agent, camera_free=True)
  u = config.updates_per_step

  @jax.jit  # traced once: lax.cond reuses the trace that eval_shape made for the metrics' shapes
  def run(ts, batches, keys):
    main, free = batches
    ts, metrics = jax.lax.scan(update_step, ts, (main, keys[:u]))
    metrics = jax.tree_util.tree_map(jnp.mean, metrics)
    if free is not None:
      ts, _ = jax.lax.scan(free_step, ts, (free, keys[u:]))
    return ts, metrics

  shapes = jax.eval_shape(run, train_state, batches, keys)[1]
  skip = lambda ts, *_: (ts, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))
  return jax.lax.cond(learning, run, skip, train_state, batches, keys)


def make_train_step(config, agent, env, layout: Layout) -> Callable:
  """The env-step scan body: (Carry, t) -> (Carry, per-step metrics); t = global vectorized step."""
  mesh, env_spec = layout.mesh, P(AXIS)
  env_step = jax.shard_map(
    make_env_step(config, agent, env, mesh.size),
    mesh=mesh,
    in_specs=(layout.specs, env_spec, P(), P()),
    out_specs=(layout.specs, P(None, AXIS), env_spec),
    check_vma=False,
  )
  split_envs, carry_shardings = NamedSharding(mesh, env_spec), layout.shardings(seed_axis=False)

  def train_step(carry: Carry, t):
    key, key_draws, key_update = jax.random.split(carry.key, 3)
    draws = jax.lax.with_sharding_constraint(make_draws(config, carry.ou, t, key_draws), split_envs)
    count = config.updates_per_step + config.camera_free_updates
    keys = jax.vmap(jax.random.split)(jax.random.split(key_update, count))  # (U + C, 2, 2)
    sample_keys, update_keys = keys[:, 0], keys[:, 1]
    carry, batches, (reward, done, bad) = env_step(carry, draws, t, sample_keys)
    learning = t * config.num_envs >= config.warmup_steps
    train_state, metrics = run_updates(config, agent, carry.train_state, batches, update_keys, learning)
    carry = jax.lax.with_sharding_constraint(
      dataclasses.replace(carry, train_state=train_state, key=key), carry_shardings
    )
    metrics.update(step_env_metrics(reward, done, bad), learn_steps=learning.astype(jnp.float32))
    return carry, metrics

  return train_step


def step_env_metrics(reward: jax.Array, done: jax.Array, bad: jax.Array) -> dict:
  """The env side of a step's metrics: episodes ended, mean reward, non-finite steps."""
  return dict(
    episodes=jnp.sum(done).astype(jnp.float32),
    reward_mean=jnp.mean(reward),
    nonfinite_steps=jnp.sum(bad).astype(jnp.float32),
  )


def _finished_mean(x: jax.Array, episodes: jax.Array) -> jax.Array:
  """Mean over envs that completed at least one episode (NaN when none has)."""
  ok = episodes > 0
  return jnp.where(jnp.any(ok), jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(jnp.sum(ok), 1), jnp.nan)


def env_summary(config, carry: Carry, metrics: dict, chunk) -> dict:
  """The env side of a chunk summary, from the per-step step_env_metrics (chunk_steps,) and the carry."""
  end = (chunk + 1) * config.chunk_steps * config.num_envs
  return dict(
    episodes=jnp.sum(metrics["episodes"]),
    reward_mean=jnp.mean(metrics["reward_mean"]),
    nonfinite_steps=jnp.sum(metrics["nonfinite_steps"]),
    episode_return=_finished_mean(carry.last_return, carry.episodes),
    episode_laps=_finished_mean(carry.last_laps, carry.episodes),
    episode_progress=_finished_mean(carry.last_progress, carry.episodes),
    noise_scale=exploration.noise_scale(end, config.noise_start, config.noise_end, config.noise_decay_steps),
  )


def update_summary(train_state: TrainState, metrics: dict, learn: jax.Array) -> dict:
  """The learner side of a chunk summary: update metrics averaged over the steps that learned
  (learn (chunk_steps,) of 0/1), their count, and whether the parameters are all finite."""
  learned = jnp.maximum(jnp.sum(learn), 1.0)
  summary = {k: jnp.sum(v * learn) / learned for k, v in metrics.items()}
  summary.update(learn_steps=jnp.sum(learn), train_state_finite=_all_finite(train_state).astype(jnp.float32))
  return summary


def make_train_chunk(config, agent, env, layout: Layout) -> Callable:
  """(Carry, chunk index) -> (Carry, chunk summary of scalars) for one seed."""
  train_step = make_train_step(config, agent, env, layout)

  def train_chunk(carry: Carry, chunk):
    ts = chunk * config.chunk_steps + jnp.arange(config.chunk_steps)
    carry, metrics = jax.lax.scan(train_step, carry, ts)
    learn = metrics.pop("learn_steps")
    env_metrics = {k: metrics.pop(k) for k in ("episodes", "reward_mean", "nonfinite_steps")}
    return carry, {
      **update_summary(carry.train_state, metrics, learn),
      **env_summary(config, carry, env_metrics, chunk),
    }

  return train_chunk
