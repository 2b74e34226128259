"""Trained policies from a run folder (host code that builds jittable closures).

policy = load_policy("runs/default")            # seed 0 of the run's last checkpoint
best = load_policy("runs/default", which="best") # its best training evaluation
env = policy.make_env()                          # the env it trained in (or make_env("testing"))
state = env.reset(key)
action = jax.jit(policy.act)(state.obs, mask)    # deterministic (2,) action, mask (M,) bool
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import agents
from mjx_racer.training import checkpoint, config as config_lib, run_folder
from mjx_racer.sim.env import make_env as make_racer_env
from mjx_racer.sim.track import load_track


@dataclasses.dataclass(frozen=True)
class Policy:
  """A deterministic policy of one trained seed.

  Attributes:
    sensors: sensor names in canonical order; `act` takes a mask of this length.
    act: (obs, mask) -> (2,) action; obs is ONE unbatched obs dict, mask (M,) bool. Jittable.
    make_env: (track=None, **env options) -> the run's env (training episode options), or the
      same sensors on another track.
    config: the run's TrainConfig.
    train_state: the seed's agents.TrainState.
    seed: which of the run's seeds this is.
    evaluation: for a "best" policy, the training evaluation it was kept for (env_steps,
      eval_return, eval_laps, eval_lap_time, eval_progress, eval_steps); None for "last".
  """

  sensors: tuple
  act: Callable
  make_env: Callable
  config: config_lib.TrainConfig
  train_state: agents.TrainState
  seed: int
  evaluation: dict | None = None


WHICH = ("last", "best")


def run_env(config: config_lib.TrainConfig, run_track, track=None, sensors=None, **options):
  """The env of a run (its training episode options, then `options`) on `track`, None = the run's,
  with `sensors` (None = the run's; a subset leaves the others out of the obs)."""
  options = {**config_lib.env_options(config), **options}
  return make_racer_env(
    run_track if track is None else track, config.sensors if sensors is None else sensors, **options
  )


def load_policy(run_dir: str, seed: int = 0, which: str = "last") -> Policy:
  """Loads seed `seed` of `run_dir`, from its last checkpoint or its best evaluation.

  Args:
    run_dir: a folder written by `mjx-racer train` (config.json, checkpoint.npz, best.npz).
    seed: index in [0, K) of the run's seeds.
    which: "last" (where training stopped) or "best" (the seed's best evaluation during training:
      most laps, then highest return; Policy.evaluation says which evaluation that was).
  Returns:
    Policy. Raises ValueError for a missing / damaged checkpoint or a bad seed index.
  """
  if which not in WHICH:
    raise ValueError(f"which must be 'last' or 'best', got {which!r}")
  config, track_json, _ = run_folder.read_run(run_dir)
  if not 0 <= int(seed) < config.seeds:
    raise ValueError(f"seed must be in [0, {config.seeds}) for this run, got {seed}")
  agent = agents.make_agent(config.agent, config.sensors)
  shapes = jax.eval_shape(agent.init, jax.ShapeDtypeStruct((2,), jnp.uint32))
  template = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((config.seeds,) + s.shape, s.dtype), shapes)
  expect = dict(sensors=list(config.sensors), algo=config.agent.algo)
  if which == "last":
    stacked, _ = checkpoint.load(os.path.join(run_dir, checkpoint.FILENAME), template, expect, prefix=".train_state")
    evaluation = None
  else:
    path = os.path.join(run_dir, checkpoint.BEST_FILENAME)
    if not os.path.isfile(path):
      raise ValueError(f"{path}: no best checkpoint (the run has not evaluated yet; it needs eval_every > 0)")
    stacked, meta = checkpoint.load(path, template, expect)
    evaluation = meta["best"][int(seed)]
  train_state = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[int(seed)]), stacked)
  track = load_track(track_json)

  def act(obs, mask) -> jax.Array:
    return agent.act(train_state, obs, mask)

  return Policy(
    sensors=config.sensors,
    act=act,
    make_env=functools.partial(run_env, config, track),
    config=config,
    train_state=train_state,
    seed=int(seed),
    evaluation=evaluation,
  )
