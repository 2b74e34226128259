"""Off-policy training loop (DDPG or NAF, with or without Sensor Dropout), fully jitted per chunk.

Outline (K seeds are vmapped; one seed shown; D devices on a 1-D mesh, axis "dev"):

  carry = init_carry(key)                         # agent, replay, N env states, OU, masks, keys
  for chunk in range(num_chunks):                 # Python: logging, evaluation, checkpoints only
    carry, summary = train_chunk(carry, chunk)    # jit: lax.scan of chunk_steps train_step's
      train_step:                                 # one vectorized step of all N envs
        make_draws: OU increment, warm-up actions, reset keys, masks of all N envs
        env_step (shard_map: each device its N/D envs and its slice of the replay ring):
          a = act_batch(params, obs, mask) + noise_scale(t) * OU   (uniform random during warmup)
          env.step (vmapped) -> replay.insert -> episode stats
          auto-reset of finished envs (fresh random-start state, new mask, OU zeroed)
          its B/D share of each of the U minibatches (replay.stratified_sample)
        U x update_step: agent.update on the whole minibatch       (after warmup)
    evaluate(train_state)                         # jit: deterministic episode(s), all sensors on

Exploration: OU noise per env (theta, sigma, long-run accelerator mean
`ou_mean_accel`), scaled by a linear decay from noise_start to noise_end; on top, with
probability `brake_prob` per env and step, the accelerator is replaced by a uniform brake in
[-1, 0] (a saturated throttle is never lifted into braking by additive noise); with
`brake_anneal` that probability decays with the noise scale.
Sensor Dropout while acting: one dropping configuration per env per EPISODE,
drawn from P at every reset (the updates draw their own per-sample masks).
Keys: seed k starts from fold_in(PRNGKey(S), k); the carry's key is split at each
step and the used halves are never stored back, so a run resumed from a checkpoint
(taken at a chunk boundary) continues bit for bit.

Devices (`--devices D`, default all; under jax.distributed the devices of every
process): every env-indexed leaf of the carry (env states, OU, masks, episode
stats, the replay ring's env axis) is split into D blocks of N/D consecutive envs;
parameters, optimizer state, the key and the ring pointer are replicated. The run
does not depend on D but through floating-point reduction order:
- the step's randomness is drawn for all N envs at once as global arrays and split
  with the envs (threefry is partitionable: env i gets the same numbers however the
  array is split); nothing inside the shard_map draws;
- the minibatch is stratified over envs (replay.stratified_sample: S = gcd(B, N)
  strata of N/S envs with B/S samples each) from one key on every device, so device
  d draws exactly samples d*B/D .. (d+1)*B/D - 1 of the minibatch one device would
  draw; D must therefore divide both N and B (make_mesh says so otherwise);
- the update runs on the whole minibatch, split over the devices with the parameters
  replicated, under jit's SPMD partitioner rather than inside shard_map. It turns
  the gradient of a minibatch mean into per-device partial sums plus an all-reduce
  (what lax.pmean of per-device gradients does) and does the same for every other
  minibatch reduction the agents make: batch-norm statistics, weighted means (a
  truncated sample weighs 0) and the best configuration of the auxiliary loss. A
  per-device loss with pmean'd gradients would compute those from B/D samples, and
  the run would depend on D.
Checkpoints hold whole (gathered) arrays, so a run resumes on any D; under
jax.distributed every process runs the same loop and only process 0 writes RUN.

Status: `main` returns 0 when training completes and 130 after Ctrl-C (SIGINT),
which finishes the running chunk, writes a checkpoint and exits; `--resume RUN`
continues from it. It returns 3 when a chunk leaves non-finite parameters or
losses (TrainingDiverged): nothing of that chunk is logged or checkpointed.

Faults: an env step whose physics (or reward, or float observation) is non-finite
ends that env's episode only (it is reset) and is stored as discarded, so it is
never learned from; `nonfinite_steps` counts them in metrics.csv. A process killed
at any moment loses at most the chunks since the last checkpoint: the checkpoint,
config.json and the rewritten metrics.csv are replaced atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mjx_racer.learn import agents, exploration, replay, sensor_dropout
from mjx_racer.sim import spec
from mjx_racer.training import checkpoint, config as config_lib
from mjx_racer.learn.agents import TrainState
from mjx_racer.sim.env import make_env
from mjx_racer.training.logger import Logger
from mjx_racer.sim.track import load_track
from mjx_racer.types import PRNGKey

INTERRUPTED = 130
DIVERGED = 3
AXIS = "dev"
"""Name of the device-mesh axis the envs, the replay ring and the minibatch are split over."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
  """Everything one seed's training changes (the lax.scan carry; checkpointed whole).

  Attributes:
    train_state: agent parameters, targets, optimizer and batch-norm state.
    buffer: replay ring buffer.
    env_state: brax State of the N envs (leading dim N).
    ou: (N, 2) Ornstein-Uhlenbeck state per env.
    mask: (N, M) bool acting dropping configuration per env (fixed for an episode).
    is_first: (N,) bool, env_state.obs is the first observation of its episode.
    episode_return: (N,) return of the running episode.
    last_return: (N,) return of each env's last completed episode.
    last_laps: (N,) laps of each env's last completed episode.
    last_progress: (N,) meters driven in each env's last completed episode.
    episodes: (N,) int32 completed episodes per env.
    key: PRNG key (split before every use).
  """

  train_state: TrainState
  buffer: replay.ReplayBuffer
  env_state: State
  ou: jax.Array
  mask: jax.Array
  is_first: jax.Array
  episode_return: jax.Array
  last_return: jax.Array
  last_laps: jax.Array
  last_progress: jax.Array
  episodes: jax.Array
  key: PRNGKey


@dataclasses.dataclass(frozen=True)
class Trainer:
  """Jitted pieces of a run, all over a leading seed axis K.

  Attributes:
    init: keys (K, 2) -> Carry with leading K, laid out on the mesh.
    chunk: (Carry, chunk index) -> (Carry, summary {name: (K,)} replicated).
    evaluate: TrainState (leading K) -> {eval_return, eval_laps, eval_lap_time, eval_progress, eval_steps,
      eval_lapped}: (K,) (make_evaluate).
    agent, env, eval_env: the built objects.
    layout: the device mesh and where each Carry leaf lies on it (asynchronous: the learner's device).
    pipeline: the asynchronous run's pieces (config.asynchronous), else None.
  """

  init: Callable
  chunk: Callable
  evaluate: Callable
  agent: agents.Agent
  env: object
  eval_env: object
  layout: "Layout"
  pipeline: "Pipeline | None" = None


def seed_keys(config: config_lib.TrainConfig) -> jax.Array:
  """(K, 2) uint32 keys; seed k gets fold_in(PRNGKey(S), k)."""
  base = jax.random.PRNGKey(config.seed)
  return jnp.stack([jax.random.fold_in(base, k) for k in range(config.seeds)])


def _where_done(done: jax.Array, new, old):
  """Per-env select over a pytree: leaves of `new` where done (N,), else `old`."""
  def pick(a, b):
    return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

  return jax.tree_util.tree_map(pick, new, old)


def _acting_masks(config, key: PRNGKey, n: int) -> jax.Array:
  """(n, M) acting masks: a Sensor Dropout configuration per env, else all sensors on."""
  m = len(config.sensors)
  if config.agent.dropout != "sensor":
    return sensor_dropout.all_on(n, m)
  return sensor_dropout.sample_masks(key, config_lib.dropout_probs(config), n)


def make_init(config, agent, env) -> Callable:
  """key -> Carry of one seed."""
  n = config.num_envs

  def init_carry(key: PRNGKey) -> Carry:
    key, key_agent, key_env, key_mask = jax.random.split(key, 4)
    env_state = jax.vmap(env.reset)(jax.random.split(key_env, n))
    example = jax.tree_util.tree_map(lambda x: x[0], env_state.obs)
    zeros = jnp.zeros((n,), jnp.float32)
    return Carry(
        train_state=agent.init(key_agent),
        buffer=replay.init(config_lib.per_env_capacity(config), n, example,
                           history_slots=config_lib.history_slots(config)),
        env_state=env_state, ou=jnp.zeros((n, 2), jnp.float32), mask=_acting_masks(config, key_mask, n),
        is_first=jnp.ones((n,), bool), episode_return=zeros, last_return=zeros + jnp.nan,
        last_laps=zeros + jnp.nan, last_progress=zeros + jnp.nan, episodes=jnp.zeros((n,), jnp.int32),
        key=key)

  return init_carry


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepDraws:
  """The randomness of one vectorized step, drawn for all N envs at once (global arrays split over
  devices with the envs, so env i gets the same numbers on any device count).

  Attributes:
    ou: (N, 2) Ornstein-Uhlenbeck state after this step's increment.
    noise: (N, 2) exploration noise (OU state times the decayed scale).
    uniform: (N, 2) warm-up actions, uniform in [-1, 1].
    brake: (N,) bool, exploration brakes this env this step (probability config.brake_prob, times
      noise_scale / noise_start with config.brake_anneal).
    brake_level: (N,) accelerator value of such a step, uniform in [-1, 0].
    reset_keys: (N, 2) key of each env's reset should this step end its episode.
    masks: (N, M) bool acting dropping configuration of the episode such a reset starts.
  """

  ou: jax.Array
  noise: jax.Array
  uniform: jax.Array
  brake: jax.Array
  brake_level: jax.Array
  reset_keys: jax.Array
  masks: jax.Array


@dataclasses.dataclass(frozen=True)
class Layout:
  """How one seed's Carry lies on the device mesh.

  Attributes:
    mesh: 1-D jax.sharding.Mesh, axis AXIS, D devices.
    specs: Carry of PartitionSpecs (one seed, no seed axis): env-indexed leaves split over AXIS.
  """

  mesh: Mesh
  specs: Carry

  def shardings(self, seed_axis: bool = True) -> Carry:
    """Carry of NamedShardings, with the leading seed axis of the jitted functions' carry or without."""
    lead = (None,) if seed_axis else ()
    return jax.tree_util.tree_map(lambda s: NamedSharding(self.mesh, P(*lead, *s)), self.specs,
                                  is_leaf=lambda x: isinstance(x, P))


def _leaf_spec(path, _) -> P:
  """Replicated: agent state, key, ring pointer; split over AXIS: the env axis of everything else."""
  name = jax.tree_util.keystr(path)
  if name.startswith((".train_state", ".key", ".buffer.insert_pos", ".buffer.count")):
    return P()
  return P(None, AXIS) if name.startswith(".buffer") else P(AXIS)


def make_mesh(config: config_lib.TrainConfig, devices: int | None = None) -> Mesh:
  """The 1-D device mesh of a run; ValueError when the envs or the minibatch cannot be split.

  Args:
    config: validated TrainConfig.
    devices: D, None = every device (jax.device_count(): the local ones, or those of all
      processes under jax.distributed, D / process_count from each).
  Returns:
    Mesh over D devices, axis AXIS.
  """
  available, processes = jax.device_count(), jax.process_count()
  d = available if devices is None else devices
  if not (isinstance(d, int) and 1 <= d <= available):
    raise ValueError(f"--devices must be between 1 and the {available} available device(s), got {d!r}")
  per_process = d // processes
  if per_process * processes != d or per_process > jax.local_device_count():
    raise ValueError(f"--devices {d} must be a multiple of the {processes} processes, at most "
                     f"{jax.local_device_count()} per process")
  for name, value, what in (("num_envs", config.num_envs, "steps num_envs / devices envs"),
                            ("batch_size", config.agent.batch_size, "samples batch_size / devices of each minibatch")):
    if value % d:
      raise ValueError(f"{name} ({value}) must be divisible by the device count {d}: each device {what}; "
                       f"choose another --devices or --{name.replace('_', '-')}")
  chosen = [dev for p in range(processes)
            for dev in sorted((x for x in jax.devices() if x.process_index == p), key=lambda x: x.id)[:per_process]]
  return Mesh(np.array(chosen), (AXIS,))


def make_draws(config, ou: jax.Array, t, key: PRNGKey) -> StepDraws:
  """This step's StepDraws for all N envs (t = global vectorized step)."""
  n = config.num_envs
  key_noise, key_random, key_reset, key_mask, key_brake, key_level = jax.random.split(key, 6)
  scale = exploration.noise_scale(t * n, config.noise_start, config.noise_end, config.noise_decay_steps)
  mean = jnp.array([0.0, config.ou_mean_accel], jnp.float32)
  ou, noise = exploration.ou_step(ou, key_noise, config.ou_theta, config.ou_sigma, scale, mean)
  if config.brake_prob > 0:
    rate = config.brake_prob * (scale / config.noise_start if config.brake_anneal else 1.0)
    brake = jax.random.bernoulli(key_brake, rate, (n,))
    brake_level = jax.random.uniform(key_level, (n,), minval=-1.0, maxval=0.0)
  else:  # static: brake exploration off costs no draws
    brake, brake_level = jnp.zeros((n,), bool), jnp.zeros((n,), jnp.float32)
  return StepDraws(ou=ou, noise=noise, uniform=jax.random.uniform(key_random, (n, 2), minval=-1.0, maxval=1.0),
                   brake=brake, brake_level=brake_level,
                   reset_keys=jax.random.split(key_reset, n), masks=_acting_masks(config, key_mask, n))


def exploration_action(policy: jax.Array, draws: StepDraws, warm: jax.Array) -> jax.Array:
  """(N, 2) acting actions: uniform during warm-up; after it the policy plus noise, clipped to
  [-1, 1], with the accelerator replaced by draws.brake_level where draws.brake."""
  explore = jnp.clip(policy + draws.noise, -1.0, 1.0)
  explore = explore.at[:, 1].set(jnp.where(draws.brake, draws.brake_level, explore[:, 1]))
  return jnp.where(warm, explore, draws.uniform)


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
        obs=carry.env_state.obs, action=action, reward=reward, done=state.info["termination"] > 0,
        truncation=state.info["truncation"] > 0, is_first=carry.is_first, discard=bad)
    ret = carry.episode_return + reward

    def reset_done(s):
      return _where_done(done, jax.vmap(env.reset)(draws.reset_keys), s)

    env_state = jax.lax.cond(jnp.any(done), reset_done, lambda s: s, state)
    carry = dataclasses.replace(
        carry, env_state=env_state, ou=exploration.ou_reset(draws.ou, done),
        mask=jnp.where(done[:, None], draws.masks, carry.mask), is_first=done,
        episode_return=jnp.where(done, 0.0, ret), last_return=jnp.where(done, ret, carry.last_return),
        last_laps=jnp.where(done, state.metrics["laps"], carry.last_laps),
        last_progress=jnp.where(done, state.metrics["progress"], carry.last_progress),
        episodes=carry.episodes + done.astype(jnp.int32))
    return carry, data, (reward, done, bad)

  return transition


def _sample_batches(config, buffer: replay.ReplayBuffer, sample_keys: jax.Array, shard, num_shards: int):
  """U minibatch shares (U, B/D, ...) of device `shard` of D (replay.stratified_sample), one per key."""
  return jax.vmap(lambda k: replay.stratified_sample(buffer, k, config.agent.batch_size, config.agent.gamma,
                                                     shard, num_shards, config.agent.n_step))(sample_keys)


def make_env_step(config, agent, env, num_shards: int) -> Callable:
  """The per-device part of a train step, run inside shard_map on a device's N/D envs and replay slice.

  (Carry, StepDraws, t, sample keys (U, 2)) -> (Carry, minibatch shares (U, B/D, ...), per-env
  (reward, done, non-finite) (N/D,)); the Carry's train_state is read, not changed.
  """
  transition = make_transition(config, agent, env)

  def env_step(carry: Carry, draws: StepDraws, t, sample_keys):
    carry, data, out = transition(carry, draws, t)
    carry = dataclasses.replace(carry, buffer=replay.insert(carry.buffer, data))
    batches = _sample_batches(config, carry.buffer, sample_keys, jax.lax.axis_index(AXIS), num_shards)
    return carry, batches, out

  return env_step


def make_update_step(config, agent) -> Callable:
  """The gradient-update scan body: (TrainState, (minibatch (B, ...), key)) -> (TrainState, metrics)."""
  def update_step(train_state, batch_key):
    batch, key = batch_key
    train_state, metrics = agent.update(train_state, batch, key)
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items() if k != "best_config"}
    return train_state, metrics

  return update_step


def _updates(config, agent, train_state, batches, keys, learning):
  """U updates on batches (U, B, ...) when learning (lax.cond), else the state unchanged and zero metrics."""
  update_step = make_update_step(config, agent)

  @jax.jit  # traced once: lax.cond reuses the trace that eval_shape made for the metrics' shapes
  def run(ts, batches, keys):
    ts, metrics = jax.lax.scan(update_step, ts, (batches, keys))
    return ts, jax.tree_util.tree_map(jnp.mean, metrics)

  shapes = jax.eval_shape(run, train_state, batches, keys)[1]
  skip = lambda ts, *_: (ts, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))
  return jax.lax.cond(learning, run, skip, train_state, batches, keys)


def make_train_step(config, agent, env, layout: Layout) -> Callable:
  """The env-step scan body: (Carry, t) -> (Carry, per-step metrics); t = global vectorized step."""
  mesh, env_spec = layout.mesh, P(AXIS)
  env_step = jax.shard_map(make_env_step(config, agent, env, mesh.size), mesh=mesh,
                           in_specs=(layout.specs, env_spec, P(), P()),
                           out_specs=(layout.specs, P(None, AXIS), env_spec), check_vma=False)
  split_envs, carry_shardings = NamedSharding(mesh, env_spec), layout.shardings(seed_axis=False)

  def train_step(carry: Carry, t):
    key, key_draws, key_update = jax.random.split(carry.key, 3)
    draws = jax.lax.with_sharding_constraint(make_draws(config, carry.ou, t, key_draws), split_envs)
    keys = jax.vmap(jax.random.split)(jax.random.split(key_update, config.updates_per_step))  # (U, 2, 2)
    sample_keys, update_keys = keys[:, 0], keys[:, 1]
    carry, batches, (reward, done, bad) = env_step(carry, draws, t, sample_keys)
    learning = t * config.num_envs >= config.warmup_steps
    train_state, metrics = _updates(config, agent, carry.train_state, batches, update_keys, learning)
    carry = jax.lax.with_sharding_constraint(dataclasses.replace(carry, train_state=train_state, key=key),
                                             carry_shardings)
    metrics.update(_step_env_metrics(reward, done, bad), learn_steps=learning.astype(jnp.float32))
    return carry, metrics

  return train_step


def _step_env_metrics(reward: jax.Array, done: jax.Array, bad: jax.Array) -> dict:
  """The env side of a step's metrics: episodes ended, mean reward, non-finite steps."""
  return dict(episodes=jnp.sum(done).astype(jnp.float32), reward_mean=jnp.mean(reward),
              nonfinite_steps=jnp.sum(bad).astype(jnp.float32))


def _finished_mean(x: jax.Array, episodes: jax.Array) -> jax.Array:
  """Mean over envs that completed at least one episode (NaN when none has)."""
  ok = episodes > 0
  return jnp.where(jnp.any(ok), jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(jnp.sum(ok), 1), jnp.nan)


def _env_summary(config, carry: Carry, metrics: dict, chunk) -> dict:
  """The env side of a chunk summary, from the per-step _step_env_metrics (chunk_steps,) and the carry."""
  end = (chunk + 1) * config.chunk_steps * config.num_envs
  return dict(
      episodes=jnp.sum(metrics["episodes"]), reward_mean=jnp.mean(metrics["reward_mean"]),
      nonfinite_steps=jnp.sum(metrics["nonfinite_steps"]),
      episode_return=_finished_mean(carry.last_return, carry.episodes),
      episode_laps=_finished_mean(carry.last_laps, carry.episodes),
      episode_progress=_finished_mean(carry.last_progress, carry.episodes),
      noise_scale=exploration.noise_scale(end, config.noise_start, config.noise_end, config.noise_decay_steps))


def _update_summary(train_state: TrainState, metrics: dict, learn: jax.Array) -> dict:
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
    return carry, {**_update_summary(carry.train_state, metrics, learn),
                   **_env_summary(config, carry, env_metrics, chunk)}

  return train_chunk


# --- asynchronous acting and learning (config.asynchronous) ---------------------------
_ACTOR_FIELDS = ("env_state", "ou", "mask", "is_first", "episode_return", "last_return", "last_laps",
                 "last_progress", "episodes")


def acting_state(train_state: TrainState) -> TrainState:
  """What acting reads of a train state (agent.act_batch: params and batch-norm statistics): the
  optimizer state and the targets are left behind, so that each chunk copies a quarter as much."""
  return dataclasses.replace(train_state, target_params=None, opt_state=None, target_bn_state=None)


def actor_part(carry: Carry) -> Carry:
  """The actor's Carry: everything but the replay buffer, with the acting_state of the train state."""
  return dataclasses.replace(carry, buffer=None, train_state=acting_state(carry.train_state))


def learner_part(carry: Carry) -> Carry:
  """The learner's Carry: train_state, buffer and key (the env fields are None)."""
  return dataclasses.replace(carry, **{name: None for name in _ACTOR_FIELDS})


def join_parts(actor: Carry, learner: Carry) -> Carry:
  """The whole Carry (what a checkpoint holds): the learner's train_state and buffer, the actor's
  env fields and key."""
  return dataclasses.replace(actor, train_state=learner.train_state, buffer=learner.buffer)


def make_act_chunk(config, agent, env) -> Callable:
  """Actor Carry -> (actor Carry, the chunk's StepData (chunk_steps, N, ...), env summary) for one seed;
  chunk_steps env steps acting with the carry's (fixed) train_state, keys split from carry.key."""
  transition = make_transition(config, agent, env)

  def act_step(carry: Carry, t_key):
    t, key = t_key
    carry, data, (reward, done, bad) = transition(carry, make_draws(config, carry.ou, t, key), t)
    return carry, (data, _step_env_metrics(reward, done, bad))

  def act_chunk(carry: Carry, chunk):
    ts = chunk * config.chunk_steps + jnp.arange(config.chunk_steps)
    carry, (data, metrics) = jax.lax.scan(act_step, carry, (ts, jax.random.split(carry.key, config.chunk_steps)))
    return carry, data, _env_summary(config, carry, metrics, chunk)

  return act_chunk


def make_learn_chunk(config, agent) -> Callable:
  """Learner Carry -> (learner Carry, update summary) for one seed: chunk_steps x U updates on
  minibatches from the carry's buffer, keys split from carry.key. A step learns after warm-up and
  from the second chunk on (the first one's replay is still empty)."""
  u = config.updates_per_step

  def learn_step(carry: Carry, t_key):
    t, key = t_key
    keys = jax.vmap(jax.random.split)(jax.random.split(key, u))  # (U, 2, 2)
    batches = _sample_batches(config, carry.buffer, keys[:, 0], 0, 1)
    learning = (t * config.num_envs >= config.warmup_steps) & (t >= config.chunk_steps)
    train_state, metrics = _updates(config, agent, carry.train_state, batches, keys[:, 1], learning)
    return dataclasses.replace(carry, train_state=train_state), dict(metrics, learn_steps=learning.astype(jnp.float32))

  def learn_chunk(carry: Carry, chunk):
    ts = chunk * config.chunk_steps + jnp.arange(config.chunk_steps)
    carry, metrics = jax.lax.scan(learn_step, carry, (ts, jax.random.split(carry.key, config.chunk_steps)))
    learn = metrics.pop("learn_steps")
    return carry, _update_summary(carry.train_state, metrics, learn)

  return learn_chunk


def _insert_chunk(carry: Carry, data: replay.StepData) -> Carry:
  """(learner Carry, StepData (chunk_steps, N, ...)) -> learner Carry with the steps in its buffer."""
  buffer, _ = jax.lax.scan(lambda b, d: (replay.insert(b, d), None), carry.buffer, data)
  return dataclasses.replace(carry, buffer=buffer)


def _split_chunk_keys(key: PRNGKey) -> jax.Array:
  """(3, 2): the carry's next key, the actor's key and the learner's key for one chunk."""
  return jax.random.split(key, 3)


@dataclasses.dataclass(frozen=True)
class Pipeline:
  """The jitted pieces of an asynchronous run (over the seed axis K), and where they run.

  Attributes:
    act_chunk: actor Carry -> (actor Carry, StepData, env summary); on actor_device.
    learn_chunk: (learner Carry, chunk) -> (learner Carry, update summary); on the learner device.
    insert_chunk: (learner Carry, StepData) -> learner Carry.
    split_keys: keys (K, 2) -> (K, 3, 2), see _split_chunk_keys.
    actor_device, learner_device: two different local devices.
  """

  act_chunk: Callable
  learn_chunk: Callable
  insert_chunk: Callable
  split_keys: Callable
  actor_device: object
  learner_device: object


def async_devices(config) -> tuple:
  """(actor device, learner device) of an asynchronous run; ValueError when there are not two."""
  if jax.process_count() > 1:
    raise ValueError("asynchronous runs in one process (it has an actor and a learner device); "
                     f"this is process {jax.process_index()} of {jax.process_count()}")
  local = jax.local_devices()
  if len(local) < 2:
    raise ValueError(f"asynchronous needs 2 local devices (an actor and a learner), found {len(local)}; on a CPU "
                     "set XLA_FLAGS=--xla_force_host_platform_device_count=2 before JAX starts (mjx-racer does)")
  return local[0], local[1]


def _make_pipeline(config, agent, env, devices: tuple) -> Pipeline:
  actor_device, learner_device = devices
  seeds = config.seeds
  return Pipeline(
      act_chunk=jax.jit(_over_seeds(make_act_chunk(config, agent, env), seeds, extra_args=1), donate_argnums=0),
      learn_chunk=jax.jit(_over_seeds(make_learn_chunk(config, agent), seeds, extra_args=1), donate_argnums=0),
      insert_chunk=jax.jit(_over_seeds(_insert_chunk, seeds, mapped_args=1), donate_argnums=0),
      split_keys=jax.jit(jax.vmap(_split_chunk_keys)), actor_device=actor_device, learner_device=learner_device)


def episode_means(out: dict) -> dict:
  """The eval_* metrics of several episodes ({name: (E,)}): their means, except eval_lap_time, the
  mean over the episodes that lapped (0 when none did)."""
  result = {k: jnp.mean(v) for k, v in out.items()}
  lapped = jnp.sum(out["eval_lap_time"] > 0)
  result["eval_lap_time"] = jnp.sum(out["eval_lap_time"]) / jnp.maximum(lapped, 1)
  return result


def make_evaluate(config, agent, eval_env, random_env=None) -> Callable:
  """TrainState -> eval metrics of config.eval_episodes deterministic episodes (no noise, all sensors):
  the first from the fixed start of eval_env, the others from random starts of random_env (PRNGKey(1)).
  Besides the logged eval_* means, `eval_lapped` (1 for an episode that drove a lap, else 0; its
  mean over the episodes is the fraction that lapped) is what stop_when_lapped reads; it is not logged."""
  full = jnp.ones((len(config.sensors),), bool)
  extra = config.eval_episodes - 1
  if extra and random_env is None:
    raise ValueError("eval_episodes > 1 needs random_env, an eval env with random starts")

  def episode(train_state: TrainState, start: State) -> dict:
    def eval_step(carry, _):
      state, alive, ret, first_lap = carry
      nxt = eval_env.step(state, agent.act(train_state, state.obs, full))
      ret = ret + jnp.where(alive, nxt.reward, 0.0)
      first_lap = jnp.where(alive & (nxt.metrics["laps"] >= 1) & (first_lap == 0), nxt.metrics["lap_time"],
                            first_lap)
      state = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), nxt, state)
      return (state, alive & (nxt.done == 0), ret, first_lap), alive.astype(jnp.float32)

    zero = jnp.zeros((), jnp.float32)
    init = (start, jnp.ones((), bool), zero, zero)
    (state, _, ret, first_lap), alive = jax.lax.scan(eval_step, init, None, length=config.eval_max_steps)
    return dict(eval_return=ret, eval_laps=state.pipeline_state.laps.astype(jnp.float32),
                eval_lap_time=first_lap, eval_progress=state.pipeline_state.progress,
                eval_steps=jnp.sum(alive), eval_lapped=(first_lap > 0).astype(jnp.float32))

  def starts() -> State:
    fixed = jax.tree_util.tree_map(lambda x: x[None], eval_env.reset(jax.random.PRNGKey(0)))
    if not extra:
      return fixed
    random = jax.vmap(random_env.reset)(jax.random.split(jax.random.PRNGKey(1), extra))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), fixed, random)

  def episodes(train_state: TrainState) -> dict:
    return jax.vmap(episode, in_axes=(None, 0))(train_state, starts())

  def evaluate(train_state: TrainState) -> dict:
    if not extra:
      return episode(train_state, eval_env.reset(jax.random.PRNGKey(0)))
    return episode_means(episodes(train_state))

  evaluate.starts, evaluate.episodes = starts, episodes  # leading axis eval_episodes (tests)
  return evaluate


def _over_seeds(fn: Callable, seeds: int, extra_args: int = 0, mapped_args: int = 0) -> Callable:
  """vmap over the leading seed axis of the first argument (and of the `mapped_args` after it; the
  `extra_args` after those are shared); with K = 1 the axis is squeezed instead, so the lax.cond's
  inside stay real branches (vmap turns them into selects)."""
  lead = 1 + mapped_args
  if seeds > 1:
    return jax.vmap(fn, in_axes=(0,) * lead + (None,) * extra_args)

  def single(*args):
    squeezed = [jax.tree_util.tree_map(lambda x: x[0], a) for a in args[:lead]]
    out = fn(*squeezed, *args[lead:])
    return jax.tree_util.tree_map(lambda x: x[None], out)

  return single


def make_trainer(config: config_lib.TrainConfig, track_json: str, devices: int | None = None) -> Trainer:
  """Builds env, agent, the device mesh and the jitted init / chunk / evaluate.

  Cached per device-side configuration, track and mesh: host-only fields (steps and
  the log / eval / checkpoint intervals) do not rebuild or recompile anything.

  Args:
    config: validated TrainConfig.
    track_json: the track's JSON dict as a string (json.dumps(..., sort_keys=True)).
    devices: D devices of the mesh (make_mesh; None = all); ValueError when N or B cannot be split.
      An asynchronous config takes none (it uses async_devices).
  """
  host_only = dict(steps=0, log_every=0, eval_every=0, checkpoint_every=0)
  config = dataclasses.replace(config, **host_only)
  if config.asynchronous:
    if devices is not None:
      raise ValueError(f"--devices does not apply to an asynchronous run (it acts on one device and learns on "
                       f"another), got --devices {devices}")
    return _make_trainer(config, track_json, Mesh(np.array([async_devices(config)[1]]), (AXIS,)))
  return _make_trainer(config, track_json, make_mesh(config, devices))


@functools.lru_cache(maxsize=8)
def _make_trainer(config: config_lib.TrainConfig, track_json: str, mesh: Mesh) -> Trainer:
  track = load_track(json.loads(track_json))
  env = make_env(track, config.sensors, **config_lib.env_options(config))
  eval_env = make_env(track, config.sensors, **config_lib.eval_env_options(config))
  random_env = (make_env(track, config.sensors, **config_lib.eval_env_options(config, random_start=True))
                if config.eval_episodes > 1 else None)
  agent = agents.make_agent(config.agent, config.sensors)
  init_one = make_init(config, agent, env)
  template = jax.eval_shape(init_one, jax.ShapeDtypeStruct((2,), jnp.uint32))
  layout = Layout(mesh=mesh, specs=jax.tree_util.tree_map_with_path(_leaf_spec, template))
  init = _over_seeds(init_one, config.seeds)
  chunk = _over_seeds(make_train_chunk(config, agent, env, layout), config.seeds, extra_args=1)
  evaluate = _over_seeds(make_evaluate(config, agent, eval_env, random_env), config.seeds)
  carry, replicated = layout.shardings(), NamedSharding(mesh, P())
  pipeline = _make_pipeline(config, agent, env, async_devices(config)) if config.asynchronous else None
  return Trainer(init=jax.jit(init, out_shardings=carry),
                 chunk=jax.jit(chunk, donate_argnums=0, out_shardings=(carry, replicated)),
                 evaluate=jax.jit(evaluate, out_shardings=replicated), agent=agent, env=env, eval_env=eval_env,
                 layout=layout, pipeline=pipeline)


# --- host side: the loop between chunks, checkpoints, CLI ------------------------------
class TrainingDiverged(RuntimeError):
  """A chunk produced non-finite parameters or losses; training stopped, the last checkpoint is kept."""


def _meta(config, track_json: dict) -> dict:
  """Manifest entries a checkpoint must match to be resumed or loaded (most telling first)."""
  return dict(sensors=list(config.sensors), algo=config.agent.algo, dropout=config.agent.dropout,
              seeds=config.seeds, num_envs=config.num_envs, config=dict(config_lib.to_dict(config), steps=None),
              config_hash=config_lib.config_hash(config, track_json))


def _first_difference(saved, ours, prefix: str = "") -> tuple | None:
  """(field path, saved value, our value) of the first differing config field, or None."""
  for key in ours:
    a, b = saved.get(key), ours[key]
    if isinstance(a, dict) and isinstance(b, dict):
      found = _first_difference(a, b, f"{prefix}{key}.")
      if found:
        return found
    elif a != b:
      return f"{prefix}{key}", a, b
  return None


def _check_compatible(path: str, saved: dict, meta: dict) -> None:
  """ValueError naming the first setting in which the checkpoint's run differs from this run."""
  found = next(((k, saved[k], meta[k]) for k in ("sensors", "algo", "dropout", "seeds", "num_envs")
                if k in saved and saved[k] != meta[k]), None)
  if found is None and isinstance(saved.get("config"), dict):
    found = _first_difference(saved["config"], meta["config"])
  if found is None and saved.get("config_hash") != meta["config_hash"]:
    found = ("track or configuration hash", saved.get("config_hash"), meta["config_hash"])
  if found is not None:
    key, theirs, ours = found
    raise ValueError(f"{path}: checkpoint was made with {key}={theirs!r} but this run has {key}={ours!r}; "
                     "a checkpoint only continues the run that wrote it (same sensors, architecture and settings)")


class _SigintFlag:
  """Host only: the first Ctrl-C asks the loop to checkpoint and stop after the running chunk."""

  def __init__(self):
    self.raised = False

  def __enter__(self):
    self._old = signal.signal(signal.SIGINT, self._handle)
    return self

  def _handle(self, signum, frame):
    if self.raised:  # a second Ctrl-C aborts at once
      raise KeyboardInterrupt
    self.raised = True

  def __exit__(self, *exc):
    signal.signal(signal.SIGINT, self._old)


def _template(trainer: Trainer, config) -> Carry:
  return jax.eval_shape(trainer.init, jax.ShapeDtypeStruct((config.seeds, 2), jnp.uint32))


def _restore(trainer: Trainer, config, ckpt_path: str, meta: dict) -> tuple:
  """(carry, chunks done, logger state) from the run's checkpoint; ValueError if it cannot continue."""
  saved = checkpoint.read_manifest(ckpt_path)["meta"]
  _check_compatible(ckpt_path, saved, meta)
  done, total = saved.get("chunks_done"), config_lib.num_chunks(config)
  if not isinstance(done, int) or isinstance(done, bool) or done < 0:
    raise ValueError(f"{ckpt_path}: corrupted checkpoint manifest (chunks_done={done!r})")
  if done > total:
    raise ValueError(f"steps must be >= the {saved.get('env_steps')} env steps this run has done, "
                     f"got {config.steps}")
  tree, saved = checkpoint.load(ckpt_path, _template(trainer, config))
  return jax.device_put(tree, trainer.layout.shardings()), done, saved.get("logger")


def _check_finite(summary: dict, before: int, after: int, saved: str) -> None:
  """TrainingDiverged when the chunk (env steps before..after) left non-finite parameters or losses."""
  bad = [k for k, v in summary.items() if not k.startswith("episode_") and not np.all(np.isfinite(v))]
  if np.any(np.asarray(summary["train_state_finite"]) < 1):
    bad.insert(0, "parameters")
  if bad:
    raise TrainingDiverged(f"training diverged: non-finite {', '.join(bad)} in env steps {before}-{after}; "
                           f"stopped without checkpointing, {saved}")


def _save(ckpt_path: str, carry: Carry, meta: dict) -> None:
  """Every process gathers the whole carry (a collective under jax.distributed); process 0 writes it."""
  if jax.process_count() > 1:
    carry = multihost_utils.process_allgather(carry, tiled=True)
  if jax.process_index() != 0:
    return
  _write(ckpt_path, carry, meta, "checkpoint")


def _write(path: str, tree, meta: dict, what: str) -> None:
  """checkpoint.save; an OSError (disk full, folder gone or read-only) says what was kept."""
  try:
    checkpoint.save(path, tree, meta)
  except OSError as e:
    raise OSError(e.errno, f"{e.strerror or e}; the {what} was not written and the previous one is kept",
                  path) from e


def eval_rank(result: dict) -> tuple:
  """How best.npz ranks one seed's evaluations (higher is better): the most laps, and among equal
  laps the highest return (a slow lap beats a fast crash). `result`: eval_laps (absent in records
  older than it: 0) and eval_return."""
  return float(result.get("eval_laps", 0.0)), float(result["eval_return"])


class _BestKeeper:
  """Host only: RUN/best.npz holds, per seed, the train state of its best evaluation so far, by
  eval_rank.

  The last checkpoint is where training stopped; this one is the policy that drove best in the
  deterministic evaluation (eval_episodes episodes, ranked by their means; `load_policy(RUN,
  which="best")`). Its manifest lists, per seed, the evaluation it won with. Every process calls
  `add` alike (the gather is a collective); process 0 writes.
  """

  def __init__(self, run_dir: str, meta: dict, seeds: int, resume: bool):
    self.path, self.meta, self.tree = os.path.join(run_dir, checkpoint.BEST_FILENAME), meta, None
    self.best = [None] * seeds
    if resume and os.path.isfile(self.path):
      saved = checkpoint.read_manifest(self.path)["meta"]
      if saved.get("config_hash") == meta["config_hash"] and len(saved.get("best", [])) == seeds:
        self.best = saved["best"]

  def add(self, result: dict, train_state, env_steps: int) -> None:
    laps = np.asarray(result.get("eval_laps", np.zeros_like(result["eval_return"])), np.float64)
    scores = np.asarray(result["eval_return"], np.float64)
    better = np.array([b is None or eval_rank(dict(eval_laps=l, eval_return=s)) > eval_rank(b)
                       for l, s, b in zip(laps, scores, self.best)])
    if jax.process_count() > 1:  # process 0's file decides; the others join the gather
      better = np.asarray(multihost_utils.broadcast_one_to_all(better))
    if not better.any():
      return
    if jax.process_count() > 1:
      train_state = multihost_utils.process_allgather(train_state, tiled=True)
    if jax.process_index() != 0:
      return
    current = jax.device_get(train_state)
    if self.tree is None and not better.all():
      self.tree = checkpoint.load(self.path, current)[0]  # resumed run: the other seeds' best so far
    pick = lambda new, old: np.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
    self.tree = current if self.tree is None else jax.tree_util.tree_map(pick, current, self.tree)
    for k in np.flatnonzero(better):
      self.best[k] = dict(env_steps=int(env_steps), **{n: float(np.asarray(v)[k]) for n, v in result.items()})
    _write(self.path, self.tree, dict(self.meta, best=self.best), "best checkpoint")

  def summary(self) -> list:
    """One line per evaluated seed: its best evaluation and where it is kept."""
    return [f"best evaluation of seed {k}: {b['eval_laps']:g} laps, lap time {b['eval_lap_time']:.1f} s, "
            f"{b['eval_progress']:,.0f} m, score {b['eval_return']:,.0f} at {b['env_steps']:,} env steps "
            f"-> {self.path} (--checkpoint best)" for k, b in enumerate(self.best) if b is not None]


class _NoLogger:
  """Host only: the logger of processes other than 0 under jax.distributed (process 0 writes the run folder)."""

  def add_chunk(self, summary: dict) -> None:
    pass

  def add_eval(self, result: dict) -> None:
    pass

  def write_rows(self, env_steps: int) -> None:
    pass

  def progress(self, *args) -> None:
    pass

  def state(self) -> dict:
    return {}

  def close(self) -> None:
    pass


def _connect_processes(mesh: Mesh) -> None:
  """Host only: under jax.distributed, one tiny collective over the mesh while the processes are still in
  step. It sets up the CPU collectives (gloo), whose first rendezvous gives up after 30 s, less than the
  processes' compile times of the first chunk may differ by; once set up, they wait as long as needed."""
  if jax.process_count() == 1:
    return
  ones = jax.make_array_from_callback((mesh.size,), NamedSharding(mesh, P(AXIS)),
                                      lambda index: np.ones(mesh.size, np.int32)[index])
  jax.block_until_ready(jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, P()))(ones))


def _any_process(flag: bool) -> bool:
  """Host only: True when `flag` is set on any process (every process must call it)."""
  if jax.process_count() == 1:
    return flag
  return bool(np.any(multihost_utils.process_allgather(np.array([flag]))))


def _write_record(run_dir: str, record: dict) -> None:
  text = json.dumps(record, indent=1).encode()
  checkpoint.write_atomic(os.path.join(run_dir, "config.json"), lambda f: f.write(text))


def run(config: config_lib.TrainConfig, track_json: dict, run_dir: str, resume: bool = False,
        on_chunk: Callable | None = None, record: dict | None = None, devices: int | None = None) -> int:
  """Trains (or continues) a run in `run_dir`; host code.

  Every input is checked (config, track, checkpoint) before anything is written.

  Args:
    config: validated TrainConfig.
    track_json: the track's JSON dict (recorded in RUN/config.json).
    run_dir: output folder (config.json, metrics.csv, checkpoint.npz, TensorBoard events).
    resume: continue from run_dir/checkpoint.npz, appending to metrics.csv (from the start
      when the run was stopped before its first checkpoint).
    on_chunk: optional hook called with the finished chunk count after each chunk (tests).
    record: written atomically to RUN/config.json once the inputs are checked (the CLI's
      config_lib.run_record, with its preset's name). None: a new run records config_lib.run_record
      with no preset name (so `mjx-racer eval RUN` and load_policy read it); a resume keeps its own.
    devices: D devices to split the envs, replay and minibatch over (None = all; see make_mesh).
      Under jax.distributed every process calls `run` alike and only process 0 writes run_dir.
  Returns:
    0 when all chunks ran, 130 when stopped by SIGINT (a checkpoint was written).
    Raises ValueError for a checkpoint that cannot continue this run or a device count that
    does not divide num_envs and batch_size, TrainingDiverged for non-finite parameters or
    losses, OSError when the run folder cannot be written.
  """
  t0 = time.time()
  if record is None and not resume:
    record = config_lib.run_record(config, track_json, "")
  track_key = json.dumps(track_json, sort_keys=True)
  trainer = make_trainer(config, track_key) if devices is None else make_trainer(config, track_key, devices)
  _connect_processes(trainer.layout.mesh)
  ckpt_path, meta = os.path.join(run_dir, checkpoint.FILENAME), _meta(config, track_json)
  if resume and os.path.exists(ckpt_path):
    carry, start, log_state = _restore(trainer, config, ckpt_path, meta)
  else:
    if resume:
      print(f"{ckpt_path}: no checkpoint yet; starting the run from the beginning", file=sys.stderr)
    carry, start, log_state = trainer.init(np.asarray(seed_keys(config))), 0, None
  total, per_chunk = config_lib.num_chunks(config), config_lib.chunk_env_steps(config)
  logger = _NoLogger()
  if jax.process_index() == 0:
    os.makedirs(run_dir, exist_ok=True)
    if record is not None:
      _write_record(run_dir, record)
    logger = Logger(run_dir, config.seeds, total * per_chunk, state=log_state, start_time=t0)
    mesh = trainer.layout.mesh
    where = f"{mesh.size} device(s)" + (f" of {jax.process_count()} processes" if jax.process_count() > 1 else "")
    if trainer.pipeline is not None:
      where = f"{trainer.pipeline.actor_device} acting and {trainer.pipeline.learner_device} learning (asynchronous)"
    print(f"training {config.agent.algo} ({config.agent.dropout} dropout) on {track_json['name']} with "
          f"{','.join(config.sensors)}: {config.seeds} seed(s) x {config.num_envs} envs on {where}, "
          f"{total * per_chunk} steps -> {run_dir}", file=sys.stderr, flush=True)
  saved = f"the last good checkpoint ({ckpt_path}, {start * per_chunk} env steps) is kept" if start else \
      "no checkpoint had been written yet"
  try:
    best = _BestKeeper(run_dir, meta, config.seeds, resume)
    code = _loop(config, trainer, carry, start, logger, meta, best, ckpt_path, saved, on_chunk)
  finally:
    logger.close()
  if code == 0 and jax.process_index() == 0:
    for line in best.summary():
      print(line, file=sys.stderr, flush=True)
  return code


def _loop(config, trainer, carry, start, logger, meta, best, ckpt_path, saved, on_chunk) -> int:
  """The chunks of `run` from `start`: train, check, log, evaluate, checkpoint."""
  if trainer.pipeline is not None:
    return _loop_async(config, trainer, carry, start, logger, meta, best, ckpt_path, saved, on_chunk)
  with _SigintFlag() as sigint:
    host = _HostSteps(config, start, logger, meta, best, ckpt_path, saved, on_chunk, sigint)
    for c in range(start, host.total):
      carry, summary = trainer.chunk(carry, np.int32(c))
      stop = host.after_chunk(c, jax.device_get(summary), trainer, lambda: carry.train_state)
      if host.checkpoint_due(c, stop):
        host.save(c, carry)
      if stop:
        return INTERRUPTED if stop == "interrupted" else 0
  return 0


def _loop_async(config, trainer, carry, start, logger, meta, best, ckpt_path, saved, on_chunk) -> int:
  """`_loop` of an asynchronous run. Chunk c dispatches, without waiting, the actor's chunk on its
  device (acting with the train state the learner had after chunk c - 1) and the learner's on its
  own (first inserting the steps the actor made in chunk c - 1, then updating); the two run at the
  same time. A checkpoint first inserts the chunk's steps, so that it holds a plain Carry and a
  resumed run continues bit for bit."""
  pipe = trainer.pipeline
  actor, learner, pending = start_async(pipe, carry)
  with _SigintFlag() as sigint:
    host = _HostSteps(config, start, logger, meta, best, ckpt_path, saved, on_chunk, sigint)
    for c in range(start, host.total):
      actor, learner, pending, env_summary, update_summary = async_chunk(pipe, actor, learner, pending, c)
      summary = {**jax.device_get(env_summary), **jax.device_get(update_summary)}
      stop = host.after_chunk(c, summary, trainer, lambda: learner.train_state)
      if host.checkpoint_due(c, stop):
        learner, pending = pipe.insert_chunk(learner, pending), None
        host.save(c, join_parts(actor, learner))
      if stop:
        return INTERRUPTED if stop == "interrupted" else 0
  return 0


def start_async(pipe: Pipeline, carry: Carry) -> tuple:
  """(actor Carry on the actor's device, learner Carry, no pending steps) of a whole Carry."""
  return jax.device_put(actor_part(carry), pipe.actor_device), learner_part(carry), None


def async_chunk(pipe: Pipeline, actor: Carry, learner: Carry, pending, c: int) -> tuple:
  """Dispatches chunk c of an asynchronous run without waiting for it (host code).

  Returns (actor, learner, pending steps, env summary, update summary): the actor has stepped
  the chunk acting with the train state it was given; the learner has inserted `pending` (the
  actor's previous chunk; None = nothing) and made the chunk's updates; the actor now holds the
  learner's new train state for the next chunk, and `pending` is this chunk's steps.
  """
  # Every key is sliced before the actor's chunk is queued: an op on the actor's device would wait for it.
  keys = pipe.split_keys(actor.key)
  next_key, act_key, learn_key = keys[:, 0], keys[:, 1], jax.device_put(keys[:, 2], pipe.learner_device)
  actor, data, env_summary = pipe.act_chunk(dataclasses.replace(actor, key=act_key), np.int32(c))
  if pending is not None:
    learner = pipe.insert_chunk(learner, pending)
  learner, update_summary = pipe.learn_chunk(dataclasses.replace(learner, key=learn_key), np.int32(c))
  actor = dataclasses.replace(actor, key=next_key,
                              train_state=jax.device_put(acting_state(learner.train_state), pipe.actor_device))
  return actor, learner, jax.device_put(data, pipe.learner_device), env_summary, update_summary


class _HostSteps:
  """Host only: what `_loop` does between chunks (checks, logs, evaluations, checkpoints)."""

  def __init__(self, config, start, logger, meta, best, ckpt_path, saved, on_chunk, sigint):
    self.config, self.logger, self.meta, self.best = config, logger, meta, best
    self.ckpt_path, self.saved, self.on_chunk, self.sigint = ckpt_path, saved, on_chunk, sigint
    self.total, self.per_chunk = config_lib.num_chunks(config), config_lib.chunk_env_steps(config)
    self.rate_t, self.rate_steps = time.time(), start * self.per_chunk

  def after_chunk(self, c: int, summary: dict, trainer: Trainer, train_state: Callable) -> str | None:
    """Checks, logs and evaluates chunk c (train_state() = the state to evaluate). Returns None to go
    on, or why to stop now: "interrupted" (SIGINT) or "lapped" (stop_when_lapped)."""
    config, logger = self.config, self.logger
    before, after, last = c * self.per_chunk, (c + 1) * self.per_chunk, c + 1 == self.total
    _check_finite(summary, before, after, self.saved)
    logger.add_chunk(summary)
    lapped = False
    if config_lib.crossed(config.eval_every, before, after) or (last and config.eval_every > 0):
      state = train_state()
      result = jax.device_get(trainer.evaluate(state))
      lapped = bool(np.all(result.pop("eval_lapped") >= 1.0)) and config.stop_when_lapped and not last
      logger.add_eval(result)
      self.best.add(result, state, after)
    if config_lib.crossed(config.log_every, before, after) or last or lapped:
      logger.write_rows(after)
    now = time.time()
    logger.progress(after, (after - self.rate_steps) * config.seeds / max(now - self.rate_t, 1e-9),
                    summary["episode_return"], summary["episode_laps"])
    self.rate_t, self.rate_steps = now, after
    if self.on_chunk is not None:
      self.on_chunk(c + 1)
    if _any_process(self.sigint.raised):
      return "interrupted"
    if lapped and jax.process_index() == 0:
      print(f"\nstopping at {after:,} env steps: every evaluation episode of every seed drove a lap "
            "(stop_when_lapped); the last checkpoint is this policy", file=sys.stderr, flush=True)
    return "lapped" if lapped else None

  def checkpoint_due(self, c: int, stop: str | None) -> bool:
    before, after = c * self.per_chunk, (c + 1) * self.per_chunk
    return config_lib.crossed(self.config.checkpoint_every, before, after) or c + 1 == self.total or stop is not None

  def save(self, c: int, carry: Carry) -> None:
    after = (c + 1) * self.per_chunk
    _save(self.ckpt_path, carry, dict(self.meta, chunks_done=c + 1, env_steps=after, logger=self.logger.state()))
    self.saved = f"the last good checkpoint ({self.ckpt_path}, {after} env steps) is kept"


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Options of `mjx-racer train` (None = keep the preset's value); checked by TrainConfig.validate."""
  parser.add_argument("--config", default="cpu-default", help=f"preset: {', '.join(config_lib.PRESETS)}")
  parser.add_argument("--algo", help="ddpg or naf")
  parser.add_argument("--sensors", help="comma-separated subset of physical,laser,camera")
  parser.add_argument("--dropout", help="none, standard or sensor")
  parser.add_argument("--dropout-probs", metavar="P,P,...",
                      help="Sensor Dropout probabilities of the 2^M-1 non-empty configurations (or 2^M, empty first)")
  parser.add_argument("--aux-weight", type=float, help="lambda of the auxiliary loss (needs --dropout sensor)")
  parser.add_argument("--fusion", choices=("paper", "balanced"),
                      help="how sensor blocks join the fused state: the paper's rescaling on the blocks as they are, "
                           "or every block normalised to one scale in every dropping configuration (default: paper)")
  parser.add_argument("--sd-objective", choices=("sampled", "all"),
                      help="DDPG: the actor's Sensor Dropout loss on one sampled configuration per sample (the "
                           "paper's), or on every configuration weighted by its probability (default: sampled)")
  parser.add_argument("--critic-dropout", action=argparse.BooleanOptionalAction, default=None,
                      help="drop sensors in the critic (NAF: V and L) too (default: no, it sees every sensor)")
  parser.add_argument("--lr-decay-updates", type=int, metavar="N",
                      help="beyond the paper: every learning rate falls linearly to 0 over N updates (0 = constant)")
  parser.add_argument("--n-step", type=int, help="n of the n-step returns (1 = one-step targets, the paper's)")
  parser.add_argument("--start-speed-max", type=float, metavar="V",
                      help="training resets draw their speed from [start_speed, V] m/s (0 = off: every reset at start_speed)")
  parser.add_argument("--start-history", action=argparse.BooleanOptionalAction, default=None,
                      help="the frame stacks of a moving training reset show the car moving (default: no)")
  parser.add_argument("--brake-prob", type=float, metavar="P",
                      help="probability per env and step that exploration brakes by a uniform amount")
  parser.add_argument("--brake-anneal", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: the brake probability decays with the exploration-noise scale")
  parser.add_argument("--grad-clip", type=float, metavar="G", help="clip each network's gradient to global norm G (0 = off)")
  parser.add_argument("--twin-critic", action=argparse.BooleanOptionalAction, default=None,
                      help="DDPG, beyond the paper: TD3's clipped double Q (two critics, the smaller target)")
  parser.add_argument("--target-noise", type=float, metavar="SIGMA",
                      help="DDPG, beyond the paper: TD3's target policy smoothing noise std (0 = off)")
  parser.add_argument("--simultaneous-updates", action=argparse.BooleanOptionalAction, default=None,
                      help="DDPG, beyond the paper: the actor's gradient from the critic before this update's "
                           "critic step (Baselines' DDPG, brax SAC), computed alongside it (default: after it)")
  parser.add_argument("--target-batch-stats", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: the Bellman target's networks use the next-state batch's "
                           "batch-norm statistics, as the online critic does (default: running statistics)")
  parser.add_argument("--asynchronous", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: act and learn at the same time on two devices (the acting "
                           "policy is one chunk older)")
  parser.add_argument("--eval-episodes", type=int, metavar="E",
                      help="beyond the paper: deterministic episodes per evaluation (the fixed start, then random "
                           "starts); their means pick best.npz (default: the preset's)")
  parser.add_argument("--stop-when-lapped", action=argparse.BooleanOptionalAction, default=None,
                      help="beyond the paper: stop at the first evaluation in which every episode of every seed "
                           "laps (cpu-default and cpu-naf do)")
  parser.add_argument("--eval-every", type=int, metavar="N", help="env steps between evaluations (0 = never)")
  parser.add_argument("--track", help="shipped track name or track JSON path")
  parser.add_argument("--steps", type=int, help="env steps per seed, summed over envs")
  parser.add_argument("--num-envs", type=int)
  parser.add_argument("--batch-size", type=int)
  parser.add_argument("--updates-per-step", type=int, help="gradient updates per vectorized env step")
  parser.add_argument("--seeds", type=int, help="K seeds trained together (vmap)")
  parser.add_argument("--seed", type=int, help="base seed S")
  parser.add_argument("--out", help="run folder (default runs/<preset>)")
  parser.add_argument("--resume", metavar="RUN", help="continue RUN from its last checkpoint (--steps may extend it)")
  parser.add_argument("--devices", type=int, metavar="D",
                      help="devices to split envs, replay and minibatch over (default: all; any D resumes any run)")
  parser.add_argument("--coordinator", metavar="HOST:PORT",
                      help="jax.distributed coordinator (process 0's address); or JAX_COORDINATOR_ADDRESS")
  parser.add_argument("--num-processes", type=int, metavar="P", help="processes of a multi-host run; or JAX_NUM_PROCESSES")
  parser.add_argument("--process-id", type=int, metavar="I", help="this process, 0 .. P-1; or JAX_PROCESS_ID")


_OVERRIDES = ("algo", "sensors", "dropout", "dropout_probs", "critic_dropout", "aux_weight", "fusion", "sd_objective", "lr_decay_updates", "n_step",
              "start_speed_max", "start_history",
              "brake_prob", "brake_anneal", "grad_clip", "twin_critic", "simultaneous_updates", "target_noise", "target_batch_stats", "asynchronous", "stop_when_lapped", "eval_episodes", "eval_every", "track", "steps", "num_envs",
              "batch_size", "updates_per_step", "seeds", "seed")


def _probs(text: str | None) -> tuple | None:
  if text is None:
    return None
  try:
    return tuple(float(p) for p in text.split(","))
  except ValueError:
    raise ValueError(f"--dropout-probs must be comma-separated numbers, got {text!r}") from None


def read_run(run_dir: str) -> tuple:
  """(TrainConfig, track JSON dict, preset name) of a run folder; ValueError if it is not a run."""
  path = os.path.join(run_dir, "config.json")
  if not os.path.isfile(path):
    raise ValueError(f"{run_dir}: not a training run (no config.json); give a folder written by "
                     "`mjx-racer train --out`")
  try:
    with open(path, "rb") as f:
      record = json.loads(f.read().decode())
    config, track_json = config_lib.from_record(record)
    return config, track_json, str(record.get("preset", ""))
  except KeyError as e:
    raise ValueError(f"{path}: not a valid run configuration (missing key {e})") from None
  except (ValueError, TypeError, AttributeError) as e:
    raise ValueError(f"{path}: not a valid run configuration ({e})") from None


def _resolve_args(args) -> tuple:
  """(config, track JSON dict, run dir, resume, config.json record or None) from parsed CLI args.

  Nothing is written here; `run` writes the record once the checkpoint is checked too.
  """
  if args.resume:
    extra = [k for k in _OVERRIDES if k != "steps" and getattr(args, k, None) is not None]
    if extra or args.out:
      raise ValueError(f"--resume continues a run as configured; only --steps may change (got --{(extra or ['out'])[0].replace('_', '-')})")
    config, track_json, preset = read_run(args.resume)
    record = None
    if args.steps is not None:
      config = dataclasses.replace(config, steps=args.steps).validate()
      record = config_lib.run_record(config, track_json, preset)
    return config, track_json, args.resume, True, record
  overrides = {k: getattr(args, k, None) for k in _OVERRIDES}
  overrides["dropout_probs"] = _probs(overrides["dropout_probs"])
  config = config_lib.resolve(args.config, **overrides)
  track_json = load_track(config.track).to_json()
  run_dir = args.out or os.path.join("runs", args.config)
  if os.path.exists(os.path.join(run_dir, checkpoint.FILENAME)):
    raise ValueError(f"--out {run_dir} already holds a run; use --resume {run_dir} or another --out")
  return config, track_json, run_dir, False, config_lib.run_record(config, track_json, args.config)


def _env_int(name: str) -> int | None:
  text = os.environ.get(name)
  try:
    return None if text is None else int(text)
  except ValueError:
    raise ValueError(f"{name} must be an integer, got {text!r}") from None


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:
  """Host only: jax.distributed.initialize for a multi-process run; must come before JAX uses a device.

  Each argument left None is read from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID.
  Returns False (nothing done) when none of the three is given; ValueError when only some are.
  """
  coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
  num_processes = _env_int("JAX_NUM_PROCESSES") if num_processes is None else num_processes
  process_id = _env_int("JAX_PROCESS_ID") if process_id is None else process_id
  given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
  if all(v is None for v in given.values()):
    return False
  missing = [k for k, v in given.items() if v is None]
  if missing:
    raise ValueError(f"a multi-process run needs --coordinator, --num-processes and --process-id (or "
                     f"JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); missing {missing[0]}")
  if num_processes < 1 or not 0 <= process_id < num_processes:
    raise ValueError(f"--process-id must be in 0 .. --num-processes - 1 and --num-processes >= 1, "
                     f"got {process_id} and {num_processes}")
  jax.distributed.initialize(coordinator, num_processes, process_id)
  return True


def main(args) -> int:
  """`mjx-racer train`: 0 when done, 130 after Ctrl-C (checkpoint written), 3 when training diverged
  (one line on stderr, the last checkpoint kept); ValueError on bad input, OSError on an unwritable run."""
  config, track_json, run_dir, resume, record = _resolve_args(args)
  init_distributed(args.coordinator, args.num_processes, args.process_id)
  try:
    return run(config, track_json, run_dir, resume, record=record, devices=args.devices)
  except TrainingDiverged as e:
    print(f"mjx-racer: error: {e}", file=sys.stderr)
    return DIVERGED


# --- measurements used by `mjx-racer bench` (host code) ------------------------------
def replay_bytes_per_transition(sensors, config: config_lib.TrainConfig, image_size: int = spec.IMAGE_SIZE) -> int:
  """Replay bytes per stored transition for a sensor set with `config`'s per-env capacity and
  start-history slots (shapes only, nothing allocated)."""
  specs = spec.observation_specs(sensors, image_size)
  example = {k: jnp.zeros(shape, dtype) for k, (shape, dtype) in specs.items()}
  buffer = jax.eval_shape(lambda: replay.init(config_lib.per_env_capacity(config), 1, example,
                                              history_slots=config_lib.history_slots(config)))
  return replay.bytes_per_transition(buffer)


def throughput_config(track: str, sensors, num_envs: int, batch_size: int, updates_per_step: int, steps: int,
                      algo: str = "ddpg", hidden: int = 200, asynchronous: bool = False, preset: str = "smoke",
                      **overrides) -> config_lib.TrainConfig:
  """The config `throughput` times: `preset` learning from the first vectorized step, Sensor Dropout, no aux
  loss; `overrides`: further config fields (config_lib.resolve), e.g. simultaneous_updates=True."""
  return config_lib.resolve(preset, track=track, sensors=",".join(sensors), num_envs=num_envs,
                            batch_size=batch_size, updates_per_step=updates_per_step, algo=algo,
                            steps=max(steps, 4 * num_envs * 50), warmup_steps=num_envs,
                            buffer_capacity=max(num_envs * 256, 8 * batch_size), chunk_steps=50,
                            dropout="sensor", aux_weight=0.0, hidden=hidden, asynchronous=asynchronous,
                            stop_when_lapped=False, eval_every=0, **overrides)


def warm_trainer(config: config_lib.TrainConfig, devices: int = 1) -> tuple:
  """(trainer, carry after one compiled chunk: its buffer holds chunk_steps steps of every env)."""
  trainer = make_trainer(config, json.dumps(load_track(config.track).to_json(), sort_keys=True), devices)
  carry, _ = trainer.chunk(trainer.init(seed_keys(config)), jnp.int32(0))
  return trainer, jax.block_until_ready(carry)


def throughput(track: str, sensors, num_envs: int, batch_size: int, updates_per_step: int, steps: int,
               algo: str = "ddpg", hidden: int = 200, devices: int = 1, asynchronous: bool = False,
               windows: int = 3, **overrides) -> float:
  """Env steps/s of the jitted training chunks (compilation excluded), learning from the first step,
  on `devices` devices, or acting and learning at the same time on two (asynchronous): the best of
  `windows` back-to-back windows of about `steps` env steps each (brax SAC's rate in the bench is
  likewise its best epoch after the first); `overrides` as in throughput_config."""
  config = throughput_config(track, sensors, num_envs, batch_size, updates_per_step, steps, algo, hidden,
                             asynchronous, **overrides)
  chunks = max(1, config_lib.num_chunks(config) - 1)
  if asynchronous:
    trainer = make_trainer(config, json.dumps(load_track(config.track).to_json(), sort_keys=True))
    state = start_async(trainer.pipeline, trainer.init(seed_keys(config)))
    state = jax.block_until_ready(async_chunk(trainer.pipeline, *state, 0)[:3])  # compiles every piece
    state = jax.block_until_ready(async_chunk(trainer.pipeline, *state, 1)[:3])  # now with pending steps

    def advance(state, c):
      return async_chunk(trainer.pipeline, *state, c)[:3]
    first = 2
  else:
    trainer, state = warm_trainer(config, devices)

    def advance(carry, c):
      return trainer.chunk(carry, jnp.int32(c))[0]
    first = 1
  best = 0.0
  for w in range(windows):
    t = time.perf_counter()
    for c in range(first + w * chunks, first + (w + 1) * chunks):
      state = advance(state, c)
    jax.block_until_ready(state)
    best = max(best, chunks * config_lib.chunk_env_steps(config) / (time.perf_counter() - t))
  return best
