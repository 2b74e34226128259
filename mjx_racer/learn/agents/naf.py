"""NAF (Gu et al. 2016; paper supplementary A) with Sensor Dropout and the
auxiliary loss of section 4.

  Q(s, a) = V(s) + A(s, a),   A(s, a) = -1/2 (a - mu(s))^T P(s) (a - mu(s)),
  P(s) = L(s) L(s)^T,         L lower triangular, entries sigmoid(.) (paper), plus
                              naf_min_diag on the diagonal so P is positive definite.

Two extractor stacks, as in the paper: "mu" (tanh head, lr actor_lr) and "value"
(head [V, L entries], lr critic_lr); Sensor Dropout masks mu, and the value stack too
only when critic_dropout (else it sees every sensor). The single loss is
  mean_i w_i (Q(s_i, a_i) - y_i)^2 + L_aux + preact_reg * mean_i ||z_i||^2,
  y_i = reward_scale r_i + discount_i V~(s'_i), z = mu's pre-tanh output
(max_a Q~(s', a) = V~(s')). For L_aux, Q~(s, mu~_{c_j}(s)) uses the target V~, the
target P~ and the full-sensor target mu~ (all sensors on); as A~ <= 0 with maximum
at the full-sensor mu~, c* is the configuration closest to it in the P~ metric
(the full configuration itself whenever it has positive probability).

With `config_critic` (beyond the paper) the value stack reads the sample's configuration c_i
after its first layer: V(s, c), L(s, c), and y_i = ... + discount_i V~(s'_i, c_i), so that
Q(s, a, c) = V(s, c) + A is the value of driving on with mu_c, whose maximum V(s, c) the
sub-policy mu_c reaches (the auxiliary loss ranks with c = every sensor).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import sensor_dropout
from mjx_racer.learn.agents import common
from mjx_racer.learn.replay import Transition
from mjx_racer.sim import spec
from mjx_racer.types import PRNGKey

_ROWS, _COLS = np.tril_indices(spec.ACTION_SIZE)


def lower_triangular(raw: jax.Array, min_diag: float) -> jax.Array:
  """L from raw head outputs.

  Args:
    raw: (B, A(A+1)/2) pre-sigmoid entries in np.tril_indices order.
    min_diag: > 0 added to the diagonal.

  Returns:
    (B, A, A) lower-triangular L with diagonal > min_diag.
  """
  n = spec.ACTION_SIZE
  l = jnp.zeros(raw.shape[:1] + (n, n)).at[:, _ROWS, _COLS].set(jax.nn.sigmoid(raw))
  return l + min_diag * jnp.eye(n)


def advantage(action: jax.Array, mu: jax.Array, l: jax.Array) -> jax.Array:
  """A = -1/2 (a - mu)^T L L^T (a - mu); action, mu (B, A), l (B, A, A) -> (B,)."""
  d = jnp.einsum("bji,bj->bi", l, action - mu)  # L^T (a - mu), (B, A)
  return -0.5 * jnp.sum(jnp.square(d), axis=-1)


def make_naf(config: common.AgentConfig, sensors: tuple) -> common.Agent:
  """Builds a NAF agent (config must be validated)."""
  n_l = len(_ROWS)
  mu_net = common.make_policy_net(config, sensors)
  num_sensors = len(mu_net.sensors)
  value_net = common.make_net(config, sensors, 1 + n_l, extra_size=common.condition_size(config, num_sensors))
  nets, lrs = {"mu": mu_net, "value": value_net}, {"mu": config.actor_lr, "value": config.critic_lr}
  probs = sensor_dropout.config_probs(num_sensors, config.dropout_probs)

  def policy(params, bn, obs, mask, train, key=None):
    out, new_bn = mu_net.apply(params, bn, obs, mask, train, dropout_key=key)
    return jnp.tanh(out), new_bn

  def value(params, bn, obs, mask, cond, train, key=None):
    """(V, L, new BN state); with config_critic V(s, c) and L(s, c) of the configuration masks `cond`."""
    extra = common.with_condition(config, None, cond)
    out, new_bn = value_net.apply(params, bn, obs, mask, train, extra=extra, dropout_key=key)
    return out[:, 0], lower_triangular(out[:, 1:], config.naf_min_diag), new_bn

  def aux_term(mu, state, batch: Transition):
    tp, tb = state.target_params, state.target_bn_state
    b = batch.reward.shape[0]
    full = sensor_dropout.all_on(b, num_sensors)
    feats, _ = mu_net.extract(tp["mu"], tb["mu"], batch.obs, False)
    sub = jax.vmap(lambda m: jnp.tanh(mu_net.trunk(tp["mu"], mu_net.fuse(feats, m), mask=m)[0]))(
      common.all_config_masks(num_sensors, b)
    )  # (N, B, A)
    mu_full, _ = policy(tp["mu"], tb["mu"], batch.obs, full, False)
    _, l, _ = value(tp["value"], tb["value"], batch.obs, full, full, False)
    # Q~ = V~ + A~; V~(s_i) is the same for every configuration, so only A~ is ranked
    # (adding V~ first would round small advantages away in float32).
    q = jax.vmap(lambda a: advantage(a, mu_full, l))(sub)  # (N, B)
    target, best = common.best_config_targets(sub, q, batch.weight, probs)
    return common.aux_loss(mu, target, batch.weight, config.aux_weight), best

  def loss(params, state, batch: Transition, mask, key_mu, key_value):
    tp, tb, bn = state.target_params, state.target_bn_state, state.bn_state
    v_mask, key_value = common.critic_inputs(config, mask, key_value)
    next_v, _, _ = value(tp["value"], tb["value"], batch.next_obs, v_mask, mask, config.target_batch_stats)
    y = jax.lax.stop_gradient(config.reward_scale * batch.reward + batch.discount * next_v)
    mu_pre, mu_bn = mu_net.apply(params["mu"], bn["mu"], batch.obs, mask, True, dropout_key=key_mu)
    mu = jnp.tanh(mu_pre)
    v, l, v_bn = value(params["value"], bn["value"], batch.obs, v_mask, mask, True, key_value)
    q = v + advantage(batch.action, mu, l)
    td = common.weighted_mean(jnp.square(q - y), batch.weight)
    aux, best = aux_term(mu, state, batch) if config.aux_weight > 0 else (jnp.zeros(()), jnp.full((), -1, jnp.int32))
    metrics = dict(
      critic_loss=td,
      actor_loss=jnp.zeros(()),
      aux_loss=aux,
      best_config=best,
      q_mean=common.weighted_mean(q, batch.weight),
      v_mean=common.weighted_mean(v, batch.weight),
      target_q_mean=common.weighted_mean(y, batch.weight),
    )
    penalty = common.preact_penalty(mu_pre, batch.weight, config.preact_reg)
    return td + aux + penalty, ({"mu": mu_bn, "value": v_bn}, metrics)

  def update(state: common.TrainState, batch: Transition, key: PRNGKey):
    key_mask, key_drop = jax.random.split(key)
    key_mu, key_value = common.dropout_keys(key_drop, config, 2)
    mask = common.training_masks(key_mask, config, num_sensors, batch.reward.shape[0])
    (_, (new_bn, metrics)), grads = jax.value_and_grad(loss, has_aux=True)(
      state.params, state, batch, mask, key_mu, key_value
    )
    params, opt_state, norms = {}, {}, {}
    for name in nets:
      params[name], opt_state[name], norms[name] = common.adam_step(
        state.params[name], grads[name], state.opt_state[name], lrs[name], config.grad_clip, config.lr_decay_updates
      )
    state = dataclasses.replace(state, params=params, opt_state=opt_state, bn_state=new_bn, step=state.step + 1)
    metrics = dict(metrics, critic_grad_norm=norms["value"], actor_grad_norm=norms["mu"])
    return common.update_targets(state, config.tau), metrics

  def act_batch(state: common.TrainState, obs, mask):
    return policy(state.params["mu"], state.bn_state["mu"], obs, mask, False)[0]

  def q_value(state: common.TrainState, obs, action, mask):
    mu = act_batch(state, obs, mask)
    v_mask = common.critic_inputs(config, mask, None)[0]  # what V and L read in training
    v, l, _ = value(state.params["value"], state.bn_state["value"], obs, v_mask, mask, False)
    return v + advantage(action, mu, l)

  def policy_features(state: common.TrainState, obs, mask):
    feats, _ = mu_net.extract(state.params["mu"], state.bn_state["mu"], obs, False)
    fused = mu_net.fuse(feats, mask)
    return fused, mu_net.trunk(state.params["mu"], fused, mask=mask)[1]

  def value_terms(state: common.TrainState, obs, mask):
    """(V (B,), L (B, A, A), mu (B, A)) of the online networks in eval mode; V and L read what they
    read in training (every sensor unless critic_dropout)."""
    v_mask = common.critic_inputs(config, mask, None)[0]
    v, l, _ = value(state.params["value"], state.bn_state["value"], obs, v_mask, mask, False)
    return v, l, act_batch(state, obs, mask)

  return common.Agent(
    init=lambda key: common.init_train_state(key, nets, lrs),
    act=lambda state, obs, mask: common.unbatched_act(act_batch, state, obs, mask),
    act_batch=act_batch,
    update=update,
    q_value=q_value,
    policy_features=policy_features,
    loss_fns=dict(loss=loss, value_terms=value_terms),
    config=config,
    sensors=mu_net.sensors,
    feature_widths=mu_net.feature_widths,
    policy_net="mu",
  )
