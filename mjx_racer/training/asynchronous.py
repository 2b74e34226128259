"""Asynchronous acting and learning (config.asynchronous): an actor and a learner on two devices.

Chunk c dispatches, without waiting, the actor's chunk on its device (acting with the train
state the learner had after chunk c - 1) and the learner's on its own (first inserting the
steps the actor made in chunk c - 1, then updating); the two run at the same time. So the
acting policy is one chunk (chunk_steps updates) older than in the synchronous loop.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import replay
from mjx_racer.learn.agents import TrainState
from mjx_racer.training import step as step_lib
from mjx_racer.training.acting import make_draws
from mjx_racer.training.carry import Carry
from mjx_racer.training.sharding import over_seeds
from mjx_racer.types import PRNGKey

_ACTOR_FIELDS = (
  "env_state",
  "ou",
  "mask",
  "is_first",
  "episode_return",
  "last_return",
  "last_laps",
  "last_progress",
  "episodes",
)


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
  transition = step_lib.make_transition(config, agent, env)

  def act_step(carry: Carry, t_key):
    t, key = t_key
    carry, data, (reward, done, bad) = transition(carry, make_draws(config, carry.ou, t, key), t)
    return carry, (data, step_lib.step_env_metrics(reward, done, bad))

  def act_chunk(carry: Carry, chunk):
    ts = chunk * config.chunk_steps + jnp.arange(config.chunk_steps)
    carry, (data, metrics) = jax.lax.scan(act_step, carry, (ts, jax.random.split(carry.key, config.chunk_steps)))
    return carry, data, step_lib.env_summary(config, carry, metrics, chunk)

  return act_chunk


def make_learn_chunk(config, agent) -> Callable:
  """Learner Carry -> (learner Carry, update summary) for one seed: chunk_steps x U updates on
  minibatches from the carry's buffer, keys split from carry.key. A step learns after warm-up and
  from the second chunk on (the first one's replay is still empty)."""
  count = config.updates_per_step + config.camera_free_updates

  def learn_step(carry: Carry, t_key):
    t, key = t_key
    keys = jax.vmap(jax.random.split)(jax.random.split(key, count))  # (U + C, 2, 2)
    batches = step_lib.sample_all(config, carry.buffer, keys[:, 0], 0, 1)
    learning = (t * config.num_envs >= config.warmup_steps) & (t >= config.chunk_steps)
    train_state, metrics = step_lib.run_updates(config, agent, carry.train_state, batches, keys[:, 1], learning)
    return dataclasses.replace(carry, train_state=train_state), dict(metrics, learn_steps=learning.astype(jnp.float32))

  def learn_chunk(carry: Carry, chunk):
    ts = chunk * config.chunk_steps + jnp.arange(config.chunk_steps)
    carry, metrics = jax.lax.scan(learn_step, carry, (ts, jax.random.split(carry.key, config.chunk_steps)))
    learn = metrics.pop("learn_steps")
    return carry, step_lib.update_summary(carry.train_state, metrics, learn)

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
    raise ValueError(
      "asynchronous runs in one process (it has an actor and a learner device); "
      f"this is process {jax.process_index()} of {jax.process_count()}"
    )
  local = jax.local_devices()
  if len(local) < 2:
    raise ValueError(
      f"asynchronous needs 2 local devices (an actor and a learner), found {len(local)}; on a CPU "
      "set XLA_FLAGS=--xla_force_host_platform_device_count=2 before JAX starts (mjx-racer does)"
    )
  return local[0], local[1]


def make_pipeline(config, agent, env, devices: tuple) -> Pipeline:
  """The jitted actor, learner and insert programs of an asynchronous run on devices (actor, learner)."""
  actor_device, learner_device = devices
  seeds = config.seeds
  return Pipeline(
    act_chunk=jax.jit(over_seeds(make_act_chunk(config, agent, env), seeds, extra_args=1), donate_argnums=0),
    learn_chunk=jax.jit(over_seeds(make_learn_chunk(config, agent), seeds, extra_args=1), donate_argnums=0),
    insert_chunk=jax.jit(over_seeds(_insert_chunk, seeds, mapped_args=1), donate_argnums=0),
    split_keys=jax.jit(jax.vmap(_split_chunk_keys)),
    actor_device=actor_device,
    learner_device=learner_device,
  )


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
  actor = dataclasses.replace(
    actor, key=next_key, train_state=jax.device_put(acting_state(learner.train_state), pipe.actor_device)
  )
  return actor, learner, jax.device_put(data, pipe.learner_device), env_summary, update_summary
