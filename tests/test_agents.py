"""Tests for mjx_racer.learn.agents (DDPG, NAF, shared code) and the meta-controller."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.learn import agents, exploration, meta_controller, replay
from mjx_racer.learn.agents import common, naf

ALGOS = ["ddpg", "naf"]
SMALL = dict(hidden=16)


def _obs(seed, batch, sensors=("physical", "laser")):
  rng = np.random.default_rng(seed)
  full = dict(
    physical=rng.uniform(-50, 200, (batch, 10)).astype(np.float32),
    laser=rng.uniform(0, 100, (batch, 4, 19)).astype(np.float32),
    camera=rng.integers(0, 256, (batch, 4, 64, 64, 3)).astype(np.uint8),
  )
  return {s: full[s] for s in sensors}


def _batch(seed, batch=8, sensors=("physical", "laser"), reward=1.0, discount=0.99):
  rng = np.random.default_rng(seed + 100)
  return replay.Transition(
    obs=_obs(seed, batch, sensors),
    action=rng.uniform(-1, 1, (batch, 2)).astype(np.float32),
    reward=np.full(batch, reward, np.float32),
    discount=np.full(batch, discount, np.float32),
    next_obs=_obs(seed + 1, batch, sensors),
    weight=np.ones(batch, np.float32),
  )


SD = dict(dropout="sensor", aux_weight=0.3, head_init_scale=1.0, hidden=16)
"""The config most tests share (one compile per algo for the whole module)."""


@functools.lru_cache(maxsize=None)
def _compiled(config, sensors=("physical", "laser")):
  """(agent, jitted init, jitted update), cached: compiling an update takes seconds."""
  agent = agents.make_agent(config, sensors)
  return agent, jax.jit(agent.init), jax.jit(agent.update)


def _leaves_close(a, b):
  """All leaves allclose, compared on the host (eager jnp ops compile per shape)."""
  a, b = jax.device_get((a, b))
  return all(np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _leaves_equal(a, b):
  a, b = jax.device_get((a, b))
  return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_naf_p_positive_definite_and_advantage_peaks_at_mu():
  rng = np.random.default_rng(0)
  raw = jnp.asarray(rng.normal(0, 5, (200, 3)), jnp.float32)
  l = naf.lower_triangular(raw, 1e-3)
  assert np.allclose(np.triu(np.asarray(l), 1), 0)
  p = np.einsum("bij,bkj->bik", l, l)
  assert (np.linalg.eigvalsh(p) > 0).all()
  mu = jnp.asarray(rng.uniform(-1, 1, (200, 2)), jnp.float32)
  a = jnp.asarray(rng.uniform(-1, 1, (200, 2)), jnp.float32)
  np.testing.assert_array_equal(naf.advantage(mu, mu, l), 0.0)
  adv = np.asarray(naf.advantage(a, mu, l))
  assert (adv < 0).all()
  d = np.asarray(a - mu)
  np.testing.assert_allclose(adv, -0.5 * np.einsum("bi,bij,bj->b", d, p, d), rtol=1e-4)


@pytest.mark.parametrize("algo", ALGOS)
def test_agent_q_is_max_at_policy_for_naf_and_shapes(algo):
  agent = agents.make_agent(agents.AgentConfig(algo=algo, **SMALL), ("physical", "laser"))
  state = jax.jit(agent.init)(jax.random.key(0))
  obs = _obs(0, 5)
  mask = np.ones((5, 2), bool)
  act = jax.jit(agent.act_batch)(state, obs, mask)
  assert act.shape == (5, 2) and (np.abs(act) <= 1).all()
  single = jax.jit(agent.act)(state, {k: v[2] for k, v in obs.items()}, mask[2])
  np.testing.assert_allclose(single, act[2], rtol=1e-5, atol=1e-7)
  if algo == "naf":
    q_value = jax.jit(agent.q_value)
    q_mu = q_value(state, obs, act, mask)
    q_other = q_value(state, obs, np.clip(act + 0.3, -1, 1), mask)
    assert (np.asarray(q_mu) > np.asarray(q_other)).all()


def _train(agent, state, batch, steps):
  def body(carry, key):
    return agent.update(carry, batch, key)

  return jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps)))(state, jax.random.key(7))


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("discount,tau,expected", [(0.0, 1e-3, 0.5), (0.5, 0.1, 1.0)])
def test_probe_critic_converges(algo, discount, tau, expected):
  """Constant reward 0.5; discount 0 -> Q = r; discount 0.5 and s' = s -> Q = r / (1 - g)."""
  config = agents.AgentConfig(algo=algo, tau=tau, hidden=32)
  agent = agents.make_agent(config, ("physical",))
  batch = _batch(1, batch=32, sensors=("physical",), reward=0.5, discount=discount)
  # Two states, each with actions spread over [-1, 1]^2, so that Q(s, .) is pinned
  # down everywhere the actor can look (no over-estimation to exploit).
  obs = {"physical": np.repeat(batch.obs["physical"][:2], 16, axis=0)}
  batch = dataclasses.replace(batch, obs=obs, next_obs=obs)
  state, metrics = _train(agent, agent.init(jax.random.key(0)), batch, 400)
  q = agent.q_value(state, batch.obs, batch.action, np.ones((32, 1), bool))
  assert abs(float(jnp.mean(q)) - expected) < 0.03 * expected
  np.testing.assert_allclose(q, expected, rtol=0.15)  # Adam at lr 1e-3 still jitters per sample
  assert metrics["critic_loss"][-1] < 0.1 * metrics["critic_loss"][0]


@pytest.mark.parametrize("algo", ALGOS)
def test_two_seeds_differ_and_update_deterministic(algo):
  _, init, update = _compiled(agents.AgentConfig(algo=algo, **SD))
  a, b = init(jax.random.key(0)), init(jax.random.key(1))
  assert not _leaves_close(a.params, b.params)
  assert _leaves_close(a.params, a.target_params)
  batch = _batch(2)
  s1, m1 = update(a, batch, jax.random.key(5))
  s2, m2 = update(a, batch, jax.random.key(5))
  s3, _ = update(a, batch, jax.random.key(6))
  assert _leaves_equal(s1, s2) and _leaves_equal(m1, m2)
  assert not _leaves_close(s1.params, s3.params)  # different masks
  assert int(s1.step) == 1 and set(m1) >= {"critic_loss", "actor_loss", "aux_loss", "q_mean"}
  assert all(np.shape(v) == () for v in m1.values())
  assert not _leaves_close(s1.params, a.params) and not _leaves_close(s1.target_params, a.target_params)


def _zero_policy_fc0(state, name):
  """Policy output independent of features -> every sub-policy agrees."""

  def zero(params):
    net = dict(params[name])
    net["fc0"] = dict(net["fc0"], w=jnp.zeros_like(net["fc0"]["w"]))
    return dict(params, **{name: net})

  return dataclasses.replace(state, params=zero(state.params), target_params=zero(state.target_params))


@pytest.mark.parametrize("algo", ALGOS)
def test_aux_loss_zero_iff_sub_policies_agree(algo):
  _, init, update = _compiled(agents.AgentConfig(algo=algo, **SD))
  state = init(jax.random.key(3))
  batch = _batch(3)
  _, metrics = update(state, batch, jax.random.key(0))
  assert float(metrics["aux_loss"]) > 1e-4
  assert 0 <= int(metrics["best_config"]) < 3
  agreeing = _zero_policy_fc0(state, "actor" if algo == "ddpg" else "mu")
  _, metrics = update(agreeing, batch, jax.random.key(0))
  assert float(metrics["aux_loss"]) == 0.0


def test_ddpg_actor_loss_gradient_does_not_touch_critic():
  config = agents.AgentConfig(dropout="sensor", aux_weight=0.5, head_init_scale=1.0, **SMALL)
  agent = agents.make_agent(config, ("physical", "laser"))
  state = agent.init(jax.random.key(0))
  batch, mask = _batch(4), np.array([[True, False]] * 4 + [[True, True]] * 4)
  grads = jax.jit(jax.grad(lambda p: agent.loss_fns["actor"](p, state, batch, mask, None)[0]))(state.params)
  assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads["critic"]))
  assert float(jnp.abs(grads["actor"]["fc0"]["w"]).max()) > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("critic_dropout", [False, True])
def test_all_configurations_objective_is_the_expectation_of_the_sampled_one(critic_dropout):
  """sd_objective='all' = sum_j p_j (the sampled loss with every sample on configuration c_j), and its
  gradient reaches every sub-policy from every sample."""
  probs = (0.5, 0.3, 0.2)
  base = dict(
    dropout="sensor",
    dropout_probs=probs,
    aux_weight=0.3,
    head_init_scale=1.0,
    preact_reg=0.1,
    critic_dropout=critic_dropout,
    **SMALL,
  )
  sampled = agents.make_agent(agents.AgentConfig(**base), ("physical", "laser"))
  every = agents.make_agent(agents.AgentConfig(sd_objective="all", **base), ("physical", "laser"))
  state, batch = sampled.init(jax.random.key(5)), _batch(5)
  masks = np.array([[True, False], [False, True], [True, True]])  # the dropping configurations, in order
  loss = lambda agent, mask: agent.loss_fns["actor"](state.params, state, batch, mask, None)[0]
  expected = sum(p * float(loss(sampled, np.repeat(m[None], 8, 0))) for p, m in zip(probs, masks))
  assert float(loss(every, None)) == pytest.approx(expected, rel=1e-5)
  grads = jax.grad(lambda p: every.loss_fns["actor"](p, state, batch, None, None)[0])(state.params)
  assert float(jnp.abs(grads["actor"]["laser"]["conv0"]["w"]).max()) > 0.0
  assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads["critic"]))


def _laser_swapped(batch):
  return dataclasses.replace(
    batch, obs=dict(batch.obs, laser=_obs(9, 8)["laser"]), next_obs=dict(batch.next_obs, laser=_obs(10, 8)["laser"])
  )


@pytest.mark.parametrize("algo", ALGOS)
def test_sensor_mask_reaches_every_network_with_critic_dropout(algo):
  """Only 'physical' ever on, critic dropped too: laser inputs (obs AND next_obs) cannot change the update."""
  config = agents.AgentConfig(algo=algo, dropout_probs=(1, 0, 0), critic_dropout=True, **SD)
  _, init, update = _compiled(config)
  state = init(jax.random.key(0))
  batch = _batch(5)
  other = _laser_swapped(batch)
  s1, m1 = update(state, batch, jax.random.key(1))
  s2, m2 = update(state, other, jax.random.key(1))
  for k in m1:
    np.testing.assert_allclose(m1[k], m2[k], rtol=1e-5)
  for name in s1.params:
    np.testing.assert_allclose(s1.params[name]["fc0"]["w"], s2.params[name]["fc0"]["w"], rtol=1e-5)
  # Control: with all configurations possible the laser input matters.
  _, _, update_full = _compiled(dataclasses.replace(config, dropout_probs=None))
  f1, _ = update_full(state, batch, jax.random.key(1))
  f2, _ = update_full(state, other, jax.random.key(1))
  assert not _leaves_close(f1.params, f2.params)


@pytest.mark.parametrize("algo", ALGOS)
def test_critic_sees_every_sensor_by_default(algo):
  """critic_dropout=False: the policy is masked to 'physical', the critic still reads the laser."""
  config = agents.AgentConfig(algo=algo, dropout_probs=(1, 0, 0), **SD)
  assert not config.critic_dropout
  agent, init, update = _compiled(config)
  state = init(jax.random.key(0))
  batch = _batch(5)
  other = _laser_swapped(batch)
  physical = np.array([[True, False]] * 8)
  np.testing.assert_allclose(
    agent.act_batch(state, batch.obs, physical), agent.act_batch(state, other.obs, physical), rtol=1e-6
  )
  (s1, m1), (s2, m2) = update(state, batch, jax.random.key(1)), update(state, other, jax.random.key(1))
  critic = "critic" if algo == "ddpg" else "value"
  assert not np.allclose(m1["critic_loss"], m2["critic_loss"])
  assert not _leaves_close(s1.params[critic], s2.params[critic])


@pytest.mark.parametrize("algo", ALGOS)
def test_zero_weight_samples_are_ignored(algo):
  _, init, update = _compiled(agents.AgentConfig(algo=algo, **SD))
  state = init(jax.random.key(0))
  batch = _batch(6)
  weight = np.array([1, 0] * 4, np.float32)
  a = dataclasses.replace(batch, weight=weight)
  b = dataclasses.replace(a, reward=np.where(weight > 0, batch.reward, 1e6).astype(np.float32))
  (sa, ma), (sb, mb) = update(state, a, jax.random.key(0)), update(state, b, jax.random.key(0))
  np.testing.assert_allclose(ma["critic_loss"], mb["critic_loss"], rtol=1e-6)
  assert _leaves_close(sa.params, sb.params)
  _, mc = update(state, dataclasses.replace(b, weight=np.ones(8, np.float32)), jax.random.key(0))
  assert float(mc["critic_loss"]) > 1e9


def test_standard_dropout_uses_key_and_all_sensors():
  _, init, update = _compiled(agents.AgentConfig(dropout="standard", **SMALL))
  state = init(jax.random.key(0))
  s1, _ = update(state, _batch(7), jax.random.key(0))
  s2, _ = update(state, _batch(7), jax.random.key(1))
  assert not _leaves_close(s1.params, s2.params)
  _, _, update_none = _compiled(agents.AgentConfig(**SMALL))
  n1, metrics = update_none(state, _batch(7), jax.random.key(0))
  n2, _ = update_none(state, _batch(7), jax.random.key(1))
  assert _leaves_close(n1.params, n2.params)
  # aux_weight 0 skips the auxiliary loss.
  assert float(metrics["aux_loss"]) == 0.0 and int(metrics["best_config"]) == -1


@pytest.mark.parametrize(
  "kwargs,match",
  [
    (dict(algo="sac"), "algo"),
    (dict(dropout="block"), "dropout"),
    (dict(tau=2.0), "tau"),
    (dict(aux_weight=0.1), "aux_weight"),
    (dict(dropout="sensor", dropout_probs=(0.5, 0.5)), "entries"),
    (dict(actor_lr=0.0), "actor_lr"),
    (dict(standard_dropout_rate=1.0), "standard_dropout_rate"),
    (dict(critic_dropout=1), "critic_dropout"),
    (dict(twin_critic=1), "twin_critic"),
    (dict(target_batch_stats=1), "target_batch_stats"),
    (dict(target_noise=-0.1), "target_noise"),
    (dict(target_noise_clip=0.0), "target_noise_clip"),
    (dict(sd_objective="every"), "sd_objective"),
    (dict(sd_objective="all"), "dropout='sensor'"),
    (dict(algo="naf", dropout="sensor", sd_objective="all"), "algo='ddpg'"),
    (dict(algo="naf", twin_critic=True), "DDPG options"),
    (dict(algo="naf", target_noise=0.2), "DDPG options"),
    (dict(mask_input=1, dropout="sensor"), "mask_input"),
    (dict(mask_input=True), "dropout='sensor'"),
    (dict(config_critic=1, dropout="sensor"), "config_critic"),
    (dict(config_critic=True), "dropout=.sensor."),
    (dict(shared_encoder=1), "shared_encoder"),
    (dict(algo="naf", shared_encoder=True), "shared_encoder"),
    (dict(shared_encoder=True, twin_critic=True), "shared_encoder"),
    (dict(shared_encoder=True, critic_sensors=("physical",)), "shared_encoder"),
  ],
)
def test_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    agents.make_agent(agents.AgentConfig(**kwargs))


def test_ou_noise_statistics_and_seeds():
  theta, sigma, envs = 0.15, 0.2, 256

  def body(x, key):
    x, noise = exploration.ou_step(x, key, theta, sigma, scale=2.0)
    return x, (x, noise)

  init = jnp.broadcast_to(exploration.ou_init(), (envs, 2))
  _, (xs, noise) = jax.jit(lambda k: jax.lax.scan(body, init, jax.random.split(k, 300)))(jax.random.key(0))
  np.testing.assert_allclose(noise, 2.0 * xs, rtol=1e-6)
  stationary = sigma**2 / (1 - (1 - theta) ** 2)
  assert abs(float(jnp.var(xs[100:])) / stationary - 1) < 0.1
  lag1 = float(jnp.mean(xs[101:] * xs[100:-1]) / jnp.mean(xs[100:] ** 2))
  assert abs(lag1 - (1 - theta)) < 0.03
  x_a, _ = exploration.ou_step(init, jax.random.key(1))
  x_b, _ = exploration.ou_step(init, jax.random.key(2))
  assert not np.allclose(x_a, x_b)
  reset = exploration.ou_reset(x_a, np.arange(envs) % 2 == 0)
  assert (np.asarray(reset[::2]) == 0).all() and np.allclose(reset[1::2], x_a[1::2])
  assert float(exploration.noise_scale(0)) == 1.0 and float(exploration.noise_scale(10**9)) == pytest.approx(0.1)
  assert float(exploration.noise_scale(50_000)) == pytest.approx(0.55)


def test_meta_controller_shapes_gradients_and_objective():
  meta = meta_controller.make_meta_controller((6, 4, 5), hidden=8)
  params = jax.jit(meta.init)(jax.random.key(0))
  rng = np.random.default_rng(0)
  states = [jnp.asarray(rng.normal(size=(10, w)), jnp.float32) for w in (6, 4, 5)]
  q = jnp.asarray(rng.normal(size=(10, 3)), jnp.float32)

  @functools.partial(jax.jit, static_argnums=1)
  def grad(p, kind="expected_q"):
    return jax.grad(lambda p: meta_controller.meta_controller_loss(meta.apply(p, states), q, kind=kind))(p)

  logits = jax.jit(meta.apply)(params, states)
  assert logits.shape == (10, 3)
  for kind in ("expected_q", "xent"):
    assert all(float(np.abs(g).max()) > 0 for g in jax.tree_util.tree_leaves(grad(params, kind)))

  def body(p, _):
    return jax.tree_util.tree_map(lambda a, b: a - 0.5 * b, p, grad(p)), None

  trained, _ = jax.jit(lambda p: jax.lax.scan(body, p, None, 1000))(params)
  chosen = np.argmax(jax.jit(meta.apply)(trained, states), axis=-1)
  np.testing.assert_array_equal(chosen, np.argmax(q, axis=-1))
  actions = rng.uniform(-1, 1, (10, 3, 2)).astype(np.float32)
  np.testing.assert_array_equal(
    jax.jit(meta_controller.meta_select)(logits, actions), actions[np.arange(10), np.argmax(logits, -1)]
  )


@pytest.mark.parametrize("algo", ALGOS)
def test_preact_penalty_pulls_a_saturated_policy_back(algo):
  """With the policy head biased to tanh saturation, the Q term's gradient on the head bias
  vanishes; preact_reg > 0 gives a gradient that shrinks the pre-tanh output."""
  name = "actor" if algo == "ddpg" else "mu"
  loss_name = "actor" if algo == "ddpg" else "loss"
  grads = {}
  for reg in (0.0, 1e-3):
    config = agents.AgentConfig(algo=algo, hidden=16, preact_reg=reg)
    agent = agents.make_agent(config, ("physical", "laser"))
    state = agent.init(jax.random.PRNGKey(0))
    params = jax.tree_util.tree_map(lambda x: x, state.params)
    params[name]["head"]["b"] = jnp.full_like(params[name]["head"]["b"], 8.0)  # tanh(8) = 1 - 2e-7
    state = dataclasses.replace(state, params=params)
    batch = _batch(0)
    mask = jnp.ones((8, 2), bool)
    key = jax.random.PRNGKey(1)
    if algo == "ddpg":
      fn = lambda p: agent.loss_fns[loss_name](p, state, batch, mask, key)[0]
    else:
      fn = lambda p: agent.loss_fns[loss_name](p, state, batch, mask, key, key)[0]
    grads[reg] = np.asarray(jax.grad(fn)(state.params)[name]["head"]["b"])
  assert np.abs(grads[0.0]).max() < 1e-4, grads[0.0]
  assert np.all(grads[1e-3] > 1e-3), grads[1e-3]  # gradient descent lowers the bias toward 0


def test_adam_step_clips_and_returns_the_unclipped_norm():
  from mjx_racer.learn import optim

  params, grads = {"w": jnp.zeros(4)}, {"w": jnp.array([3.0, 4.0, 0.0, 0.0])}  # norm 5
  state = optim.adam(0.1).init(params)
  clipped, _, norm = common.adam_step(params, grads, state, 0.1, clip=1.0)
  assert float(norm) == pytest.approx(5.0)
  want, _ = optim.adam(0.1).update({"w": grads["w"] / 5.0}, state)
  np.testing.assert_allclose(clipped["w"], want["w"], rtol=1e-6)
  # Adam's first step is sign-like, so compare the moments: clipping must change what Adam saw
  _, s_clip, _ = common.adam_step(params, grads, state, 0.1, clip=1.0)
  _, s_free, _ = common.adam_step(params, grads, state, 0.1)
  np.testing.assert_allclose(s_clip.mu["w"], 0.1 * grads["w"] / 5.0, rtol=1e-6)
  np.testing.assert_allclose(s_free.mu["w"], 0.1 * grads["w"], rtol=1e-6)


def test_adam_step_decays_the_rate_linearly_to_zero():
  """lr_decay_updates=4: updates 1..6 are Adam's scaled by 1, 3/4, 1/2, 1/4, 0, 0."""
  from mjx_racer.learn import optim

  params, state = {"w": jnp.ones(3)}, optim.adam(0.1).init({"w": jnp.ones(3)})
  free_state = state
  for t, scale in enumerate((1.0, 0.75, 0.5, 0.25, 0.0, 0.0)):
    grads = {"w": jnp.array([1.0, -2.0, 0.5]) * (t + 1)}
    new, state, _ = common.adam_step(params, grads, state, 0.1, decay_updates=4)
    want, free_state = optim.adam(0.1).update(grads, free_state)
    np.testing.assert_allclose(new["w"] - params["w"], scale * want["w"], rtol=1e-5, atol=1e-7, err_msg=str(t))
    params = new
  assert int(state.count) == 6


def test_lr_decay_reaches_every_network_update():
  """With lr_decay_updates=1 the second update moves no parameter of either algorithm's networks."""
  for algo in ("ddpg", "naf"):
    agent = agents.make_agent(agents.AgentConfig(algo=algo, hidden=8, lr_decay_updates=1), ("physical",))
    update, batch = jax.jit(agent.update), _batch(1, 8, ("physical",))
    state = agent.init(jax.random.PRNGKey(0))
    first, _ = update(state, batch, jax.random.PRNGKey(2))
    second, _ = update(first, batch, jax.random.PRNGKey(3))
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), first.params, state.params)
    assert max(jax.tree_util.tree_leaves(moved)) > 0, algo
    still = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), second.params, first.params)
    assert max(jax.tree_util.tree_leaves(still)) == 0.0, algo


@pytest.mark.parametrize("simultaneous", [False, True])
def test_simultaneous_updates_take_the_actor_step_from_the_critic_before_its_step(simultaneous):
  """Two states that differ only in the critic's Adam moments make different critic steps. With
  simultaneous_updates the actor's step is the same from both (it reads the critic before its
  step); without, it differs (it reads the critic after). The critic's step is the same either way."""
  config = agents.AgentConfig(algo="ddpg", hidden=16, head_init_scale=1.0, simultaneous_updates=simultaneous)
  agent, init, update = _compiled(config)
  _, _, sequential = _compiled(dataclasses.replace(config, simultaneous_updates=False))
  state, batch, key = init(jax.random.PRNGKey(0)), _batch(4), jax.random.PRNGKey(5)
  first, _ = update(state, batch, key)
  critic_opt = state.opt_state["critic"]
  other = dataclasses.replace(
    state,
    opt_state=dict(
      state.opt_state,
      critic=dataclasses.replace(critic_opt, mu=jax.tree_util.tree_map(lambda m: m + 0.5, critic_opt.mu)),
    ),
  )
  second, _ = update(other, batch, key)
  assert not _leaves_close(first.params["critic"], second.params["critic"])  # the critic steps differ
  assert _leaves_equal(first.params["critic"], sequential(state, batch, key)[0].params["critic"])
  assert _leaves_equal(first.params["actor"], second.params["actor"]) == simultaneous


TD3 = dict(algo="ddpg", hidden=16, head_init_scale=1.0, reward_scale=0.5)


def _slice_critic(state, k):
  """A single-critic TrainState holding twin critic k (online and target)."""
  pick = lambda tree: jax.tree_util.tree_map(lambda x: x[k], tree)
  sub = lambda d: dict(d, critic=pick(d["critic"]))
  return dataclasses.replace(
    state,
    params=sub(state.params),
    target_params=sub(state.target_params),
    bn_state=sub(state.bn_state),
    target_bn_state=sub(state.target_bn_state),
    opt_state=dict(state.opt_state, critic=None),
  )


def test_twin_critic_target_is_the_smaller_target_q():
  # physical only: no batch norm, so train-mode values equal the eval-mode q_value.
  twin = agents.make_agent(agents.AgentConfig(twin_critic=True, **TD3), ("physical",))
  single = agents.make_agent(agents.AgentConfig(**TD3), ("physical",))
  state = jax.jit(twin.init)(jax.random.key(3))  # targets = online networks at init
  batch, mask = _batch(4, batch=16, sensors=("physical",)), np.ones((16, 1), bool)
  next_q = []
  for k in range(2):
    sk = _slice_critic(state, k)
    next_a = single.act_batch(sk, batch.next_obs, mask)
    next_q.append(np.asarray(single.q_value(sk, batch.next_obs, next_a, mask)))
  assert np.abs(next_q[0] - next_q[1]).max() > 1e-2  # the twins are different networks
  loss, (_, metrics, _) = jax.jit(twin.loss_fns["critic"])(state.params["critic"], state, batch, mask, None)
  expected = 0.5 * batch.reward + batch.discount * np.minimum(next_q[0], next_q[1])
  np.testing.assert_allclose(metrics["target_q_mean"], expected.mean(), rtol=1e-5)
  q = [np.asarray(single.q_value(_slice_critic(state, k), batch.obs, batch.action, mask)) for k in range(2)]
  np.testing.assert_allclose(metrics["q_mean"], q[0].mean(), rtol=1e-5)  # the first critic is reported
  mse = [np.mean(np.square(q[k] - expected)) for k in range(2)]
  np.testing.assert_allclose(loss, np.mean(mse), rtol=1e-4)
  new, _ = jax.jit(twin.update)(state, batch, jax.random.key(0))
  for k in range(2):  # both critics learn
    moved = [
      float(jnp.abs(a[k] - b[k]).max())
      for a, b in zip(
        jax.tree_util.tree_leaves(new.params["critic"]), jax.tree_util.tree_leaves(state.params["critic"])
      )
    ]
    assert max(moved) > 0


def test_target_policy_smoothing_adds_clipped_noise():
  batch, mask = _batch(5, batch=16), np.ones((16, 2), bool)

  def target_q(key, **kwargs):
    agent = agents.make_agent(agents.AgentConfig(**TD3, **kwargs), ("physical", "laser"))
    state = jax.jit(agent.init)(jax.random.key(3))
    loss = jax.jit(agent.loss_fns["critic"])
    return float(loss(state.params["critic"], state, batch, mask, None, key)[1][1]["target_q_mean"])

  plain = target_q(None)
  a, b = target_q(jax.random.key(1), target_noise=0.3), target_q(jax.random.key(2), target_noise=0.3)
  assert a != b and a != plain
  np.testing.assert_allclose(target_q(jax.random.key(1), target_noise=0.3, target_noise_clip=1e-7), plain, rtol=1e-5)


@pytest.mark.parametrize("algo", ALGOS)
def test_target_batch_stats_ignore_the_running_statistics(algo):
  """With target_batch_stats the Bellman target normalises the next-state batch with its own batch
  statistics: the target networks' running statistics do not change it (they do without)."""
  batch, mask = _batch(6, batch=16), np.ones((16, 2), bool)

  def target_q(batch_stats, shift):
    agent = agents.make_agent(
      agents.AgentConfig(algo=algo, hidden=16, head_init_scale=1.0, target_batch_stats=batch_stats),
      ("physical", "laser"),
    )
    state = jax.jit(agent.init)(jax.random.key(3))
    moved = jax.tree_util.tree_map(lambda x: x + shift, state.target_bn_state)  # other running mean / var
    state = dataclasses.replace(state, target_bn_state=moved)
    name = "critic" if algo == "ddpg" else "loss"
    fn = agent.loss_fns[name]
    params = state.params["critic"] if algo == "ddpg" else state.params
    args = (None,) if algo == "ddpg" else (None, None)
    return float(jax.jit(fn)(params, state, batch, mask, *args)[1][1]["target_q_mean"])

  assert target_q(True, 0.0) == pytest.approx(target_q(True, 0.5), rel=1e-6)
  assert target_q(False, 0.0) != pytest.approx(target_q(False, 0.5), rel=1e-3)


@pytest.mark.parametrize("algo", ALGOS)
def test_config_critic_values_each_configuration_by_its_own_sub_policy(algo):
  """config_critic: the critic reads the configuration, and the Bellman target of a sample with
  configuration c is r + discount * Q~(s', mu~_c(s'), c) (NAF: V~(s', c)); without it the critic's
  value does not depend on the configuration."""
  config = agents.AgentConfig(algo=algo, config_critic=True, **SD)
  agent, init, _ = _compiled(config)
  state = init(jax.random.key(2))  # targets = online networks, so eval-mode values are the target's
  batch = _batch(7)
  mask = np.array([[True, False], [False, True], [True, True], [True, False]] * 2)
  every = np.ones_like(mask)

  def value(obs, m):
    if algo == "naf":
      return np.asarray(agent.loss_fns["value_terms"](state, obs, m)[0])
    return np.asarray(agent.q_value(state, obs, agent.act_batch(state, obs, m), m))

  def target_mean(m):
    if algo == "naf":
      loss = agent.loss_fns["loss"]
      _, (_, metrics) = jax.jit(loss)(state.params, state, batch, m, None, None)
    else:
      _, (_, metrics, _) = jax.jit(agent.loss_fns["critic"])(state.params["critic"], state, batch, m, None)
    return float(metrics["target_q_mean"])

  expected = batch.reward + batch.discount * value(batch.next_obs, mask)
  np.testing.assert_allclose(target_mean(mask), expected.mean(), rtol=1e-5)
  assert abs(target_mean(mask) - target_mean(every)) > 1e-3  # the configuration changes the target
  assert np.abs(value(batch.obs, mask) - value(batch.obs, every)).max() > 1e-3
  # Control: the paper's critic sees every sensor whatever the configuration; so does its value.
  plain, plain_init, _ = _compiled(agents.AgentConfig(algo=algo, **SD))
  p_state = plain_init(jax.random.key(2))
  action = batch.action
  if algo == "naf":
    v = [np.asarray(plain.loss_fns["value_terms"](p_state, batch.obs, m)[0]) for m in (mask, every)]
  else:
    v = [np.asarray(plain.q_value(p_state, batch.obs, action, m)) for m in (mask, every)]
  np.testing.assert_allclose(v[0], v[1], rtol=1e-6)
