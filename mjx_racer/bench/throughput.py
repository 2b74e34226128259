"""Training throughput for `mjx-racer bench` (host code): the jitted chunks timed, replay bytes counted."""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp

from mjx_racer.learn import replay
from mjx_racer.sim import spec
from mjx_racer.sim.track import load_track
from mjx_racer.training import config as config_lib, presets
from mjx_racer.training.asynchronous import async_chunk, start_async
from mjx_racer.training.carry import seed_keys
from mjx_racer.training.trainer import make_trainer


def replay_bytes_per_transition(sensors, config: config_lib.TrainConfig, image_size: int = spec.IMAGE_SIZE) -> int:
  """Replay bytes per stored transition for a sensor set with `config`'s per-env capacity and
  start-history slots (shapes only, nothing allocated)."""
  specs = spec.observation_specs(sensors, image_size)
  example = {k: jnp.zeros(shape, dtype) for k, (shape, dtype) in specs.items()}
  buffer = jax.eval_shape(
    lambda: replay.init(config_lib.per_env_capacity(config), 1, example, history_slots=config_lib.history_slots(config))
  )
  return replay.bytes_per_transition(buffer)


def throughput_config(
  track: str,
  sensors,
  num_envs: int,
  batch_size: int,
  updates_per_step: int,
  steps: int,
  algo: str = "ddpg",
  hidden: int = 200,
  asynchronous: bool = False,
  preset: str = "smoke",
  **overrides,
) -> config_lib.TrainConfig:
  """The config `throughput` times: `preset` learning from the first vectorized step, Sensor Dropout, no aux
  loss; `overrides`: further config fields (presets.resolve), e.g. simultaneous_updates=True."""
  return presets.resolve(
    preset,
    track=track,
    sensors=",".join(sensors),
    num_envs=num_envs,
    batch_size=batch_size,
    updates_per_step=updates_per_step,
    algo=algo,
    steps=max(steps, 4 * num_envs * 50),
    warmup_steps=num_envs,
    buffer_capacity=max(num_envs * 256, 8 * batch_size),
    chunk_steps=50,
    dropout="sensor",
    aux_weight=0.0,
    hidden=hidden,
    asynchronous=asynchronous,
    stop_when_lapped=False,
    eval_every=0,
    **overrides,
  )


def warm_trainer(config: config_lib.TrainConfig, devices: int = 1) -> tuple:
  """(trainer, carry after one compiled chunk: its buffer holds chunk_steps steps of every env)."""
  trainer = make_trainer(config, json.dumps(load_track(config.track).to_json(), sort_keys=True), devices)
  carry, _ = trainer.chunk(trainer.init(seed_keys(config)), jnp.int32(0))
  return trainer, jax.block_until_ready(carry)


def throughput(
  track: str,
  sensors,
  num_envs: int,
  batch_size: int,
  updates_per_step: int,
  steps: int,
  algo: str = "ddpg",
  hidden: int = 200,
  devices: int = 1,
  asynchronous: bool = False,
  windows: int = 3,
  **overrides,
) -> float:
  """Env steps/s of the jitted training chunks (compilation excluded), learning from the first step,
  on `devices` devices, or acting and learning at the same time on two (asynchronous): the best of
  `windows` back-to-back windows of about `steps` env steps each (brax SAC's rate in the bench is
  likewise its best epoch after the first); `overrides` as in throughput_config."""
  config = throughput_config(
    track, sensors, num_envs, batch_size, updates_per_step, steps, algo, hidden, asynchronous, **overrides
  )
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
