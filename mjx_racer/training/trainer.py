"""Builds a run's jitted pieces (init, chunk, evaluate, distill) for a config, a track and a device mesh."""

from __future__ import annotations

import dataclasses
import functools
import json
import threading
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mjx_racer.learn import agents, distill as distill_lib
from mjx_racer.sim.env import make_env
from mjx_racer.sim.track import load_track
from mjx_racer.training import asynchronous, config as config_lib, teachers
from mjx_racer.training.carry import Carry, make_init
from mjx_racer.training.evaluator import make_evaluate
from mjx_racer.training.sharding import AXIS, Layout, leaf_spec, make_mesh, over_seeds
from mjx_racer.training.step import make_collect, make_train_chunk


@dataclasses.dataclass(frozen=True)
class Trainer:
  """Jitted pieces of a run, all over a leading seed axis K.

  Attributes:
    init: keys (K, 2) -> Carry with leading K, laid out on the mesh.
    chunk: (Carry, chunk index) -> (Carry, summary {name: (K,)} replicated).
    evaluate: TrainState (leading K) -> {eval_return, eval_laps, eval_lap_time, eval_progress, eval_steps,
      eval_lapped}: (K,) (make_evaluate).
    distill: (Carry (leading K), teacher states, teacher rings) -> (Carry, loss (K, U, N)): the
      distillation of config.distill_updates steps into the last train state (distill_carry), with
      the configuration teachers' states of teachers.teacher_states(config) and their rings of
      teachers.teacher_rings(config) (each () without any), or
      None when the config has none.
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
  layout: Layout
  pipeline: asynchronous.Pipeline | None = None
  distill: Callable | None = None


def make_trainer(config: config_lib.TrainConfig, track_json: str, devices: int | None = None) -> Trainer:
  """Builds env, agent, the device mesh and the jitted init / chunk / evaluate.

  Cached per device-side configuration, track and mesh: host-only fields (steps and
  the log / eval / checkpoint intervals) do not rebuild or recompile anything.

  Args:
    config: validated TrainConfig.
    track_json: the track's JSON dict as a string (json.dumps(..., sort_keys=True)).
    devices: D devices of the mesh (make_mesh; None = all); ValueError when N or B cannot be split.
      An asynchronous config takes none (it uses asynchronous.async_devices).
  """
  host_only = dict(steps=0, log_every=0, eval_every=0, checkpoint_every=0, keep_best=False)
  config = dataclasses.replace(config, **host_only)
  if config.asynchronous:
    if devices is not None:
      raise ValueError(
        f"--devices does not apply to an asynchronous run (it acts on one device and learns on "
        f"another), got --devices {devices}"
      )
    return _make_trainer(config, track_json, Mesh(np.array([asynchronous.async_devices(config)[1]]), (AXIS,)))
  return _make_trainer(config, track_json, make_mesh(config, devices))


@functools.lru_cache(maxsize=8)
def _make_trainer(config: config_lib.TrainConfig, track_json: str, mesh: Mesh) -> Trainer:
  track = load_track(json.loads(track_json))
  env = make_env(track, config.sensors, **config_lib.env_options(config))
  eval_env = make_env(track, config.sensors, **config_lib.eval_env_options(config))
  random_env = (
    make_env(track, config.sensors, **config_lib.eval_env_options(config, random_start=True))
    if config.eval_episodes > 1
    else None
  )
  agent = agents.make_agent(config.agent, config.sensors)
  init_one = make_init(config, agent, env)
  template = jax.eval_shape(init_one, jax.ShapeDtypeStruct((2,), jnp.uint32))
  layout = Layout(mesh=mesh, specs=jax.tree_util.tree_map_with_path(leaf_spec, template))
  init = over_seeds(init_one, config.seeds)
  chunk = over_seeds(make_train_chunk(config, agent, env, layout), config.seeds, extra_args=1)
  evaluate = over_seeds(make_evaluate(config, agent, eval_env, random_env), config.seeds)
  carry, replicated = layout.shardings(), NamedSharding(mesh, P())
  pipeline = (
    asynchronous.make_pipeline(config, agent, env, asynchronous.async_devices(config)) if config.asynchronous else None
  )
  distill = (
    jax.jit(
      over_seeds(
        distill_carry(
          config,
          agent,
          make_collect(config, agent, env, layout, config.distill_collect_steps),
          teachers.teacher_agents(config),
        ),
        config.seeds,
        mapped_args=2,
      ),
      donate_argnums=0,
      out_shardings=(carry, replicated),
    )
    if config.distill_updates
    else None
  )
  return Trainer(
    init=jax.jit(init, out_shardings=carry),
    chunk=jax.jit(chunk, donate_argnums=0, out_shardings=(carry, replicated)),
    evaluate=jax.jit(evaluate, out_shardings=replicated),
    agent=agent,
    env=env,
    eval_env=eval_env,
    layout=layout,
    pipeline=pipeline,
    distill=distill,
  )


def distill_carry(
  config: config_lib.TrainConfig, agent: agents.Agent, collect: Callable, teachers: tuple = ()
) -> Callable:
  """(carry, teacher_states=(), teacher_rings=()) -> (carry, loss (U, N)) of one seed: its train
  state distilled on its own replay ring (distill.make_distill, with the configuration `teachers`,
  their states and, if given, their rings),
  in config.distill_rounds rounds of an equal share of the steps, each round after the first
  preceded by `collect` (step.make_collect: the students drive and their states join the ring);
  keys split from the carry's."""
  distill = distill_lib.make_distill(
    agent,
    config_lib.dropout_probs(config),
    config.distill_updates // config.distill_rounds,
    config.distill_batch_size,
    config.distill_lr,
    config.distill_throttle_expectile,
    teachers,
    config.distill_ring_steps,
    config.distill_frozen,
  )

  def distill_seed(carry: Carry, teacher_states=(), teacher_rings=()):
    def distill_round(carry: Carry):
      key, key_distill = jax.random.split(carry.key)
      train_state, loss = distill(carry.train_state, carry.buffer, key_distill, teacher_states, teacher_rings)
      return dataclasses.replace(carry, train_state=train_state, key=key), loss

    def collect_and_distill(carry: Carry, _):
      return distill_round(collect(carry))

    carry, loss = distill_round(carry)
    if config.distill_rounds == 1:
      return carry, loss
    carry, more = jax.lax.scan(collect_and_distill, carry, None, length=config.distill_rounds - 1)
    return carry, jnp.concatenate([loss, more.reshape((-1,) + loss.shape[1:])])

  return distill_seed


def compile_ahead(
  trainer: Trainer, config: config_lib.TrainConfig, carry: Carry, teacher_states: tuple = (), teacher_rings: tuple = ()
) -> threading.Thread | None:
  """Starts compiling the evaluation and the distillation for `carry`'s shapes (and the
  configuration teachers' states and rings) in a background thread.

  XLA compiles a program on one core. In the thread these two compile on another core while the
  first chunk compiles, instead of after it (their XLA compilation took 14 s of a fresh clone's
  `make train`). Each jitted function keeps its executable, and the later real call reuses it. The
  thread's errors are dropped: the real call raises them. Join the thread before the first
  evaluation or distillation. None when there is nothing to compile ahead, or for an asynchronous or
  multi-process run.
  """
  jobs = []
  if config.eval_every > 0:
    jobs.append((trainer.evaluate, (carry.train_state,)))
  if trainer.distill is not None:
    jobs.append((trainer.distill, (carry, teacher_states, teacher_rings)))
  if not jobs or trainer.pipeline is not None or jax.process_count() > 1:
    return None
  jobs = [(fn, jax.tree_util.tree_map(_abstract, args)) for fn, args in jobs]  # no buffer the chunk donates

  def compile_all():
    for fn, args in jobs:
      try:
        fn.lower(*args).compile()
      except Exception:  # noqa: BLE001 - the real call compiles again and raises it
        pass

  thread = threading.Thread(target=compile_all, name="compile-ahead", daemon=True)
  thread.start()
  return thread


def _abstract(x) -> jax.ShapeDtypeStruct:
  if not isinstance(x, jax.Array):  # a teacher's NumPy leaf
    return jax.ShapeDtypeStruct(x.shape, x.dtype)
  return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding, weak_type=x.aval.weak_type)
