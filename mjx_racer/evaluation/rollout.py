"""The done-masked episode rollout: a policy drives an env, and what happens after done is masked.

    rollout = make_rollout(env, act=lambda train_state, state: agent.act(train_state, state.obs, mask))
    episode = rollout.start(env.reset(key))
    episode, records = run(rollout.step, train_state, episode, length=max_steps)
    episode.ret, episode.last["laps"], episode.steps   # return, laps at the done step, steps until done
    # without records, ending once no episode is alive (training's evaluation):
    episode, loops = run_until_done(rollout.step, train_state, rollout.start(env.reset(key)), max_steps)

Every episode of the project runs through this step: training's evaluation
(training/evaluator.py), the `mjx-racer eval` sweep (evaluation/sweep.py, batched
with vmap under one scan), the experiments' scripted reference episodes and the
tests. There is no auto-reset: the env state goes on being stepped after done
(or, with freeze=True, stays as it was at the done step); the return, the step
count and the metrics are frozen at the done step.

One step (episode_step):
  action = act(params, state)                    # deterministic policy of the episode
  nxt = env.step(state, action)
  nxt.obs = observe(params, key_step, nxt.obs)   # optional: what the policy sees (noise, failures)
  ret += reward, steps += 1, last = nxt.metrics  # while alive, i.e. up to and including the done step
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mjx_racer.types import PRNGKey

EPISODE_METRICS = ("laps", "progress", "off_track")
"""Env metrics an episode keeps at its last live step (Episode.last) unless told others."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Episode:
  """One episode in flight (unbatched; vmap batches it)."""

  state: State  # the env state; state.obs is what the policy sees
  key: Optional[jax.Array]  # split once per step for `observe`; None without one
  alive: jax.Array  # bool: the episode has not ended yet
  ret: jax.Array  # reward summed up to and including the done step, float32
  steps: jax.Array  # control steps taken until done, int32
  first_lap_time: jax.Array  # lap_time at the first live step with laps >= 1, s (0 when none)
  last: dict  # {metric: env metric at the last live step} (frozen at the done step), float32


@dataclasses.dataclass(frozen=True)
class Rollout:
  """The pure start and step of one episode (make_rollout)."""

  start: Callable  # (state, key=None) -> Episode
  step: Callable  # episode_step(params, episode) -> (episode, record)


def make_rollout(
  env,
  act: Callable,
  observe: Optional[Callable] = None,
  record: Optional[Callable] = None,
  metrics: Sequence[str] = EPISODE_METRICS,
  freeze: bool = False,
) -> Rollout:
  """The start and the lax.scan body of a done-masked episode.

  Args:
    env: a brax env whose step metrics hold 'laps', 'lap_time' and `metrics`.
    act: (params, state) -> (A,) action of the state (state.obs as observed).
    observe: (params, key, obs) -> obs applied to every stepped observation, with a key split
      from Episode.key each step; None = the env's obs as they are (Episode.key may be None).
    record: (params, episode before the step, next State) -> pytree recorded per step (the
      scan's output); None = nothing.
    metrics: env metric names kept at the last live step (Episode.last).
    freeze: keep the env state as it was at the done step instead of stepping it on. Nothing the
      episode reports depends on it; training's evaluation freezes and the sweep does not, as
      they did before they shared this rollout: XLA compiles the two programs differently, and
      each keeps its float rounding, so their numbers stay the same to the digit.
  Returns:
    Rollout(start(state, key=None) -> Episode, step(params, episode) -> (episode, record)).
    The start state is used as given: observing it (noise on the reset obs) is the caller's.
  """
  names = tuple(metrics)

  def start(state: State, key: Optional[PRNGKey] = None) -> Episode:
    if observe is not None and key is None:
      raise ValueError("an episode with `observe` needs a key")
    zero = jnp.zeros((), jnp.float32)
    return Episode(
      state=state,
      key=key,
      alive=jnp.ones((), bool),
      ret=zero,
      steps=jnp.zeros((), jnp.int32),
      first_lap_time=zero,
      last={k: zero for k in names},
    )

  def episode_step(params: Any, episode: Episode) -> tuple:
    key = episode.key
    nxt = env.step(episode.state, act(params, episode.state))
    if observe is not None:
      key, key_obs = jax.random.split(episode.key)
      nxt = nxt.replace(obs=observe(params, key_obs, nxt.obs))
    alive = episode.alive
    live = lambda new, old: jnp.where(alive, new, old)
    lapped = alive & (nxt.metrics["laps"] >= 1) & (episode.first_lap_time == 0)
    done = Episode(
      state=jax.tree_util.tree_map(live, nxt, episode.state) if freeze else nxt,
      key=key,
      alive=alive & (nxt.done == 0),
      ret=episode.ret + jnp.where(alive, nxt.reward, 0.0),
      steps=episode.steps + alive.astype(jnp.int32),
      first_lap_time=jnp.where(lapped, nxt.metrics["lap_time"], episode.first_lap_time),
      last={k: live(nxt.metrics[k], episode.last[k]) for k in names},
    )
    return done, (None if record is None else record(params, episode, nxt))

  return Rollout(start=start, step=episode_step)


def run(step: Callable, params: Any, episode: Episode, length: int, progress: Optional[Callable] = None) -> tuple:
  """`length` steps of an episode (or a vmapped batch of them) under lax.scan.

  Args:
    step: Rollout.step, or a vmap of it (then params and episode are batched to match).
    params: what act / observe / record read (a TrainState, or a tuple with per-episode masks).
    episode: from Rollout.start.
    length: control steps (Python int); an env with max_steps <= length is done by the end.
    progress: host callback(steps done) called about 10 times along the scan (jax.debug.callback), or None.
  Returns:
    (final episode, records stacked over the steps (length, ...), or None).
  """
  every = max(1, length // 10)

  def rollout_step(episode: Episode, t):
    if progress is not None:
      jax.lax.cond((t + 1) % every == 0, lambda: jax.debug.callback(progress, t + 1), lambda: None)
    return step(params, episode)

  return jax.lax.scan(rollout_step, episode, jnp.arange(length))


def run_until_done(step: Callable, params: Any, episode: Episode, length: int) -> tuple:
  """At most `length` steps of an episode (or a vmapped batch of them) under lax.while_loop, ending
  at the step after which no episode is alive.

  What it reports equals `run`'s final episode for a rollout made with freeze=True (a done episode's
  step changes nothing), without stepping episodes that have all ended: an evaluation whose cars
  leave the track after 100 steps costs 100 steps, not the episode limit. It records nothing.

  Args:
    step: Rollout.step, or a vmap of it (then params and episode are batched to match).
    params: what act / observe read.
    episode: from Rollout.start.
    length: control steps at most (Python int).
  Returns:
    (final episode, the loop's step count: the longest episode's steps, or `length`).
  """

  def any_alive(carry) -> jax.Array:
    t, episode = carry
    return (t < length) & jnp.any(episode.alive)

  def rollout_step(carry) -> tuple:
    t, episode = carry
    episode, _ = step(params, episode)
    return t + 1, episode

  loops, final = jax.lax.while_loop(any_alive, rollout_step, (jnp.zeros((), jnp.int32), episode))
  return final, loops
