"""Jitted analyses of trained policies for the experiments (pure functions, jitted at the edge).

- reference_states: episodes of a scripted centerline driver with all three sensors
  (the same states for every policy, so comparisons are paired; experiments 2, 4-8);
- sub_policy_outputs: actions and last hidden layer of all 2^M - 1 sub-policies;
- block_gradient_norms: |d mu / d S~^(i)| per sensor block of the fused state (Table 2);
- input_saliency: |d mu / d obs| per raw input (Fig. 8);
- the meta-controller baseline of Table 1: training on the uni-modal policies' processed
  states and Q values, and a policy that follows the chosen uni-modal sub-policy.

A function of a policy is built and jitted once per architecture (`arch_agent`), so
every run and seed of the same algorithm, sensors and sizes shares one compiled program.
"""

from __future__ import annotations

import functools
import types
from typing import Callable, Dict, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import agents, meta_controller, optim, sensor_dropout
from mjx_racer.training import config as config_lib
from mjx_racer.evaluation import rollout as rollout_lib, sweep as ev
from mjx_racer.sim import scene
from mjx_racer.learn.agents import common as agent_common
from mjx_racer.sim.env import make_env
from mjx_racer.evaluation.policy import Policy

from experiments.common import SENSORS, act_config

POLICY_PARAMS = {"ddpg": "actor", "naf": "mu"}
"""Name of the policy network (mu) in an agent's TrainState.params."""
CHUNK = 64
"""States per call of a jitted analysis (one compiled shape)."""
DRIVER_SPEED = 10.0
"""Target speed of the reference driver, m/s."""
DRIVER_WHEELBASE = 2.7
"""m: the steering feed-forward is atan(wheelbase * curvature) (kinematic bicycle)."""


# --- reference episodes ----------------------------------------------------------------
def driver_action(obs: dict, curvature: jax.Array, speed: float = DRIVER_SPEED) -> jax.Array:
  """Scripted centerline follower: curvature feed-forward plus trackPos / heading feedback.

  Args:
    obs: one unbatched obs dict with 'physical' (10,).
    curvature: () signed curvature of the track at the car, 1/m.
    speed: target forward speed, m/s.
  Returns:
    (2,) [steer, accel] in [-1, 1].
  """
  vx, track_pos, heading = obs["physical"][0], obs["physical"][3], obs["physical"][4]
  feed_forward = jnp.arctan(DRIVER_WHEELBASE * curvature) / scene.MAX_STEER
  steer = jnp.clip(feed_forward - 0.8 * track_pos - 1.5 * heading, -1.0, 1.0)
  return jnp.stack([steer, jnp.clip(0.3 * (speed - vx), -1.0, 1.0)])


def make_reference_rollout(env, steps: int) -> Callable:
  """key -> (obs (T, ...), alive (T,), curvature (T,)) of one scripted episode (done-masked)."""
  kappa = jnp.asarray(env.track.curvature, jnp.float32)
  curvature = lambda state: kappa[state.pipeline_state.track_index]
  episode = rollout_lib.make_rollout(
    env,
    lambda _, state: driver_action(state.obs, curvature(state)),
    record=lambda _, before, nxt: (before.state.obs, before.alive, curvature(before.state)),
  )

  def reference_rollout(key):
    _, (obs, alive, k) = rollout_lib.run(episode.step, None, episode.start(env.reset(key)), steps)
    return obs, alive, k

  return reference_rollout


@functools.lru_cache(maxsize=4)
def reference_states(track: str, episodes: int, steps: int, seed: int = 0) -> dict:
  """Scripted episodes from random starts with all three sensors (host arrays).

  Returns:
    {'obs': {sensor: (E, T, ...)}, 'alive': (E, T) bool, 'curvature': (E, T)}; the state
    at step t is the observation the policy would act on (before step t's action).
  """
  env = make_env(track, SENSORS, max_steps=steps, random_start=True)
  keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
  obs, alive, k = jax.device_get(jax.jit(jax.vmap(make_reference_rollout(env, steps)))(keys))
  return {"obs": {s: np.asarray(v) for s, v in obs.items()}, "alive": np.asarray(alive), "curvature": np.asarray(k)}


def profile_reference(profile, role: str) -> dict:
  """reference_states of the profile's circuit with that role ('training' / 'testing')."""
  return reference_states(profile.track(role), profile.reference_episodes, profile.reference_steps)


def fixed_episode(profile) -> dict:
  """The fixed episode of experiments 5 and 6: the live states of reference episode 0 of the training circuit."""
  return flat_states(profile_reference(profile, "training"), episodes=[0])[0]


def flat_states(ref: dict, episodes: Sequence[int] | None = None) -> tuple:
  """(obs {sensor: (N, ...)}, curvature (N,)) of the alive states of some (default all) episodes."""
  idx = range(ref["alive"].shape[0]) if episodes is None else episodes
  keep = np.zeros_like(ref["alive"])
  keep[list(idx)] = ref["alive"][list(idx)]
  return {s: v[keep] for s, v in ref["obs"].items()}, ref["curvature"][keep]


def subset(obs: dict, sensors: Sequence[str]) -> dict:
  return {s: obs[s] for s in sensors}


# --- per-architecture jitted analyses -----------------------------------------------------
def arch_agent(policy: Policy) -> agents.Agent:
  """The agent of the policy's architecture (training-only settings cleared, cached)."""
  return _arch_agent(act_config(policy.config).agent, policy.sensors)


@functools.lru_cache(maxsize=16)
def _arch_agent(agent_config, sensors) -> agents.Agent:
  return agents.make_agent(agent_config, sensors)


@functools.lru_cache(maxsize=16)
def _jitted(kind: str, agent_config, sensors) -> Callable:
  agent = _arch_agent(agent_config, sensors)
  build = {"sub": _sub_policy_fn, "block": _block_grad_fn, "saliency": _saliency_fn, "meta_in": _meta_input_fn}
  return jax.jit(build[kind](agent, agent_config, sensors))


def _sub_policy_fn(agent, agent_config, sensors):
  table = jnp.asarray(sensor_dropout.dropping_configs(len(sensors)))  # (N, M)

  def sub_policy_outputs(ts, obs):
    b = jax.tree_util.tree_leaves(obs)[0].shape[0]

    def one(mask):
      masks = jnp.broadcast_to(mask, (b, mask.shape[0]))
      return agent.act_batch(ts, obs, masks), agent.policy_features(ts, obs, masks)[1]

    return jax.vmap(one)(table)  # (N, B, 2), (N, B, H)

  return sub_policy_outputs


def _block_grad_fn(agent, agent_config, sensors):
  net = agent_common.make_policy_net(agent_config, sensors)
  splits = np.cumsum(net.feature_widths)  # the last piece: the mask, with mask_input

  def block_gradient_norms(ts, obs):
    b = jax.tree_util.tree_leaves(obs)[0].shape[0]
    fused, _ = agent.policy_features(ts, obs, sensor_dropout.all_on(b, len(sensors)))  # alpha = 1: the features
    params = ts.params[POLICY_PARAMS[agent_config.algo]]

    def mu(f):  # (sum K,) -> (2,)
      return jnp.tanh(net.trunk(params, f[None], mask=sensor_dropout.all_on(1, len(sensors)))[0][0])

    jac = jax.vmap(jax.jacrev(mu))(fused)  # (B, 2, fused width: sum K, + M with mask_input)
    blocks = jnp.split(jac, splits, axis=-1)[: len(splits)]
    norms = jnp.stack([jnp.sqrt(jnp.sum(jnp.square(x), axis=(1, 2))) for x in blocks], -1)  # (B, M)
    check = jnp.max(jnp.abs(jax.vmap(mu)(fused) - agent.act_batch(ts, obs, sensor_dropout.all_on(b, len(sensors)))))
    return norms, check

  return block_gradient_norms


def _saliency_fn(agent, agent_config, sensors):
  def input_saliency(ts, obs):
    def mu(o):  # one unbatched float obs -> (2,)
      o = jax.tree_util.tree_map(lambda x: x[None], o)
      return agent.act_batch(ts, o, jnp.ones((1, len(sensors)), bool))[0]

    jac = jax.vmap(jax.jacrev(mu))(obs)  # {sensor: (B, 2, ...)}
    return {k: jnp.sqrt(jnp.sum(jnp.square(v), axis=1)) for k, v in jac.items()}

  return input_saliency


def _meta_input_fn(agent, agent_config, sensors):
  def meta_inputs(ts, obs):
    mask = sensor_dropout.all_on(jax.tree_util.tree_leaves(obs)[0].shape[0], len(sensors))
    action = agent.act_batch(ts, obs, mask)
    return agent.policy_features(ts, obs, mask)[1], agent.q_value(ts, obs, action, mask), action

  return meta_inputs


def _call(kind: str, policy: Policy) -> Callable:
  return _jitted(kind, act_config(policy.config).agent, policy.sensors)


def map_states(fn: Callable, obs: dict, chunk: int = CHUNK):
  """fn(obs chunk) over the states in fixed-size chunks (the last one padded); outputs concatenated."""
  n = jax.tree_util.tree_leaves(obs)[0].shape[0]
  outs = []
  for start in range(0, n, chunk):
    part = {k: v[start : start + chunk] for k, v in obs.items()}
    pad = chunk - part[next(iter(part))].shape[0]
    part = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v for k, v in part.items()}
    outs.append(jax.device_get(fn(part)))
  return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n] if np.ndim(xs[0]) else np.stack(xs), *outs)


def sub_policy_outputs(policy: Policy, obs: dict) -> tuple:
  """(actions (N, B, 2), last hidden (N, B, H)) of the N = 2^M - 1 sub-policies (sensor_dropout order)."""
  fn = _call("sub", policy)
  batch_first = lambda o: jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), fn(policy.train_state, o))
  actions, hidden = map_states(batch_first, subset(obs, policy.sensors))
  return np.swapaxes(actions, 0, 1), np.swapaxes(hidden, 0, 1)


def block_gradient_norms(policy: Policy, obs: dict) -> np.ndarray:
  """(B, M) Frobenius norm of the Jacobian of mu (2,) w.r.t. each sensor block of the fused state."""
  fn = _call("block", policy)
  norms, check = map_states(lambda o: fn(policy.train_state, o), subset(obs, policy.sensors))
  if np.max(check) > 1e-4:
    raise ValueError(f"the rebuilt policy trunk differs from act_batch by {np.max(check)}")
  return norms


def input_saliency(policy: Policy, obs: dict) -> dict:
  """{sensor: |d mu / d input| (B, ...)}: the L2 norm over the two actions of each input's gradient."""
  fn = _call("saliency", policy)
  floats = {k: np.asarray(v, np.float32) for k, v in subset(obs, policy.sensors).items()}
  return map_states(lambda o: fn(policy.train_state, o), floats, chunk=8)


# --- meta-controller baseline (Table 1) ---------------------------------------------------------
def meta_inputs(uni: Sequence[Policy], obs: dict) -> tuple:
  """Processed states, Q values and actions of uni-modal policies (one per sensor) on states.

  Returns:
    (hidden (B, sum H), q (B, K), actions (B, K, 2)).
  """
  outs = [map_states(lambda o, p=p: _call("meta_in", p)(p.train_state, o), subset(obs, p.sensors)) for p in uni]
  return (
    np.concatenate([h for h, _, _ in outs], -1),
    np.stack([q for _, q, _ in outs], -1),
    np.stack([a for _, _, a in outs], 1),
  )


def make_meta_training(widths: Sequence[int], hidden: int, updates: int, batch: int, lr: float = 1e-3) -> Callable:
  """(MetaController, train_meta): train_meta(key, states (B, sum H), q (B, K)) -> (params, losses
  (updates,)) runs Adam on meta_controller.meta_controller_loss (cross-entropy against argmax_k Q_k)
  over random minibatches."""
  meta = meta_controller.make_meta_controller(widths, hidden)
  adam = optim.adam(lr)
  splits = np.cumsum(widths)[:-1]

  def train_meta(key, states, q):
    key_init, key_batches = jax.random.split(key)
    params = meta.init(key_init)

    def meta_update(carry, key_batch):
      params, opt_state = carry
      idx = jax.random.randint(key_batch, (batch,), 0, states.shape[0])
      loss_fn = lambda p: meta_controller.meta_controller_loss(
        meta.apply(p, jnp.split(states[idx], splits, -1)), q[idx], kind="xent"
      )
      loss, grads = jax.value_and_grad(loss_fn)(params)
      updates_, opt_state = adam.update(grads, opt_state)
      return (optim.apply_updates(params, updates_), opt_state), loss

    (params, _), losses = jax.lax.scan(meta_update, (params, adam.init(params)), jax.random.split(key_batches, updates))
    return params, losses

  return meta, train_meta


def make_meta_policy(uni_agents: Sequence[agents.Agent], meta) -> types.SimpleNamespace:
  """An agent-like object for evaluate.make_sweep: act((uni states, meta params), obs, mask)
  follows the uni-modal policy the meta-controller picks (the mask is ignored)."""

  def act(train_state, obs, mask):
    uni_states, meta_params = train_state
    hidden, actions = [], []
    for agent, ts in zip(uni_agents, uni_states):
      o = {s: jnp.asarray(obs[s])[None] for s in agent.sensors}
      m = jnp.ones((1, 1), bool)
      hidden.append(agent.policy_features(ts, o, m)[1])
      actions.append(agent.act_batch(ts, o, m))
    logits = meta.apply(meta_params, hidden)
    return meta_controller.meta_select(logits, jnp.stack(actions, 1))[0]

  return types.SimpleNamespace(act=act)


def sweep_meta(
  uni_seeds: List[List[Policy]],
  meta,
  meta_params,
  track: str,
  episodes: int,
  max_steps: int,
  levels: Dict[str, dict],
  seed: int,
) -> dict:
  """Scores of the meta-controller policies (one per seed) with all sensors, per noise level.

  The episodes have the same keys as evaluate(..., key=seed), so they start where the
  multimodal policies' episodes start and see the same noise draws.

  Args:
    uni_seeds: per sensor (SENSORS order), the seeds' uni-modal policies.
    meta: the MetaController; meta_params: its params stacked over seeds (K, ...).
    levels: {level name: {sensor: sigma}}.
  Returns:
    {level name: {'score' (K, E), 'laps', 'progress', 'off_track'}} host arrays.
  """
  first = uni_seeds[0][0]
  options = {**config_lib.env_options(first.config), **config_lib.eval_env_options(first.config, True, max_steps)}
  env = make_env(track, SENSORS, **options)
  uni_agents = [arch_agent(seeds[0]) for seeds in uni_seeds]
  policy = make_meta_policy(uni_agents, meta)
  run = jax.jit(ev.make_sweep(env, policy, SENSORS, max_steps, None, SENSORS))
  stack = lambda states: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
  train_states = (tuple(stack([p.train_state for p in seeds]) for seeds in uni_seeds), meta_params)
  key_episodes, _ = jax.random.split(jax.random.PRNGKey(seed))
  ep_keys = jax.vmap(lambda i: jax.random.fold_in(key_episodes, i))(jnp.arange(episodes))
  names = list(levels)
  sigmas = np.repeat(np.array([[levels[n][s] for s in SENSORS] for n in names], np.float32), episodes, 0)
  keys = jnp.tile(ep_keys, (len(names), 1))
  masks = jnp.ones((len(names) * episodes, len(SENSORS)), bool)
  out = jax.device_get(run(train_states, keys, masks, jnp.asarray(sigmas)))
  return {
    n: {k: np.asarray(v)[:, i * episodes : (i + 1) * episodes] for k, v in out.items()} for i, n in enumerate(names)
  }
