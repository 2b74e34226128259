"""DDPG (Lillicrap et al. 2016; paper supplementary A) with Sensor Dropout and the
auxiliary loss of section 4.

Networks: actor mu(s) = tanh(net(s)) and critic Q(s, a) = net(s, a), each with its
own feature extractors; the action enters the critic at its second hidden layer.
One update (the actor with a per-sample dropping configuration c_i, or with all of them
weighted by p_j when sd_objective='all'; the critic with the same c_i only when
critic_dropout, else with every sensor on):
  1. critic: minimise mean_i w_i (Q(s_i, a_i) - y_i)^2,
     y_i = reward_scale r_i + discount_i Q~(s'_i, mu~(s'_i))  (targets, eval mode);
  2. actor: minimise -mean_i w_i Q(s_i, mu_{c_i}(s_i)) + L_aux + preact_reg * mean ||z_i||^2
     (z the pre-tanh output), with the updated critic and stop-gradient on its parameters
     (`simultaneous_updates`, beyond the paper: with the critic before step 1, as OpenAI
     Baselines' DDPG and brax's SAC; the two gradients are then independent);
  3. targets: Polyak with tau.

Beyond the paper, two options of TD3 (Fujimoto et al. 2018) change step 1: `twin_critic`
learns two critics on the same target y_i = ... + discount_i min_k Q~_k(s'_i, a'_i) (the actor
and the auxiliary loss use the first; the twins' parameters are stacked on a leading axis of 2),
and `target_noise` smooths the target action a'_i = clip(mu~(s'_i) + clip(eps, -c, c), -1, 1),
eps ~ N(0, target_noise^2).

With `config_critic` (beyond the paper) the critic reads c_i beside the action, Q(s, a, c), and
step 1's target follows the sample's sub-policy, y_i = ... + discount_i Q~(s'_i, mu~_{c_i}(s'_i), c_i),
so that step 2 trains each mu_c on the value of driving on with its own sensors.

With `shared_encoder` (beyond the paper, as in SAC-AE and DrQ) the actor is a trunk without
extractors: mu reads the critic's features behind stop_gradient, so only step 1 trains them, and
mu~ reads the target critic's. One extraction of s by the online critic then serves steps 1 and 2
(step 2 reads the features the critic had before its step, as DrQ does), and one of s' by the
target critic serves mu~(s') and Q~(s', .).
"""

import dataclasses

import jax
import jax.numpy as jnp

from mjx_racer.learn import sensor_dropout
from mjx_racer.learn.agents import common
from mjx_racer.learn.replay import Transition
from mjx_racer.sim import spec
from mjx_racer.types import PRNGKey


def make_ddpg(config: common.AgentConfig, sensors: tuple) -> common.Agent:
  """Builds a DDPG agent (config must be validated)."""
  actor = common.make_policy_net(config, sensors)
  critic_sensors = sensors if config.critic_sensors is None else spec.check_sensors(config.critic_sensors)
  if not set(critic_sensors) <= set(sensors):
    raise ValueError(f"critic_sensors {critic_sensors} must be a subset of the policy's sensors {sensors}")
  free_sensors = tuple(s for s in sensors if s != "camera")
  if config.free_critic and (free_sensors == tuple(sensors) or not free_sensors):
    raise ValueError(f"free_critic needs the camera and another sensor, got sensors {sensors}")
  critic_sets = {"critic": critic_sensors, **({"free_critic": free_sensors} if config.free_critic else {})}
  cond_size = common.condition_size(config, len(actor.sensors))  # config_critic's mask beside the action
  critics = {
    name: common.make_net(config, s, 1, extra_size=spec.ACTION_SIZE + cond_size) for name, s in critic_sets.items()
  }
  critic = critics["critic"]
  twin = config.twin_critic
  shared = config.shared_encoder

  def critic_init(net):
    """init(key) of one critic, or of its two twins stacked on a leading axis."""
    return (lambda key: jax.vmap(net.init)(jax.random.split(key, 2))) if twin else net.init

  nets = {"actor": actor, **{name: common.NetInit(critic_init(net)) for name, net in critics.items()}}
  lrs = {name: config.actor_lr if name == "actor" else config.critic_lr for name in nets}
  num_sensors = len(actor.sensors)
  probs = sensor_dropout.config_probs(num_sensors, config.dropout_probs)
  camera_free = (
    "camera" in sensors and config.dropout == "sensor" and ("camera" not in critic_sensors or config.free_critic)
  )
  free_probs = sensor_dropout.restrict_probs(probs, [s in free_sensors for s in sensors]) if camera_free else None
  free_name = "free_critic" if config.free_critic else "critic"  # the critic of the camera-free updates

  def critic_mask(mask, key, name="critic"):
    """(mask, dropout key) of critic `name`: every sensor of its own set, else common.critic_inputs."""
    if critic_sets[name] != tuple(sensors):
      return sensor_dropout.all_on(mask.shape[0], len(critic_sets[name])), None
    return common.critic_inputs(config, mask, key)

  def policy(params, bn, obs, mask, train, key=None):
    out, new_bn = actor.apply(params, bn, obs, mask, train, dropout_key=key)
    return jnp.tanh(out), new_bn

  def sub_policy(actor_params, feats, mask, key=None):
    """(tanh mu_c(s), pre-tanh output) of the actor's trunk on features extracted elsewhere."""
    pre = actor.trunk(actor_params, actor.fuse(feats, mask, key), mask=mask)[0]
    return jnp.tanh(pre), pre

  def critic_trunk(critic_params, feats, action, mask, cond, key=None):
    """(B,) Q(s, a) (Q(s, a, c) of the configuration masks `cond` with config_critic) of the critic's
    trunk on its extracted features."""
    extra = common.with_condition(config, action, cond)
    return critic.trunk(critic_params, critic.fuse(feats, mask, key), extra)[0][:, 0]

  def shared_features(state, obs, target: bool):
    """The features the actor reads with shared_encoder: the (target) critic's in eval mode."""
    p, b = (state.target_params, state.target_bn_state) if target else (state.params, state.bn_state)
    return critic.extract(first(p["critic"]), first(b["critic"]), obs, False)[0]

  def q_fn(params, bn, obs, action, mask, cond, train, key=None, name="critic"):
    extra = common.with_condition(config, action, cond)
    out, new_bn = critics[name].apply(params, bn, obs, mask, train, extra=extra, dropout_key=key)
    return out[:, 0], new_bn

  def first(tree):
    """The first critic's parameters or statistics (the only one without twin_critic)."""
    return jax.tree_util.tree_map(lambda x: x[0], tree) if twin else tree

  def q_all(params, bn, obs, action, mask, cond, train, key=None, name="critic"):
    """(K, B) values of critic `name`'s K twins (K = 2 with twin_critic, else 1) and their new BN state."""
    if not twin:
      q, new_bn = q_fn(params, bn, obs, action, mask, cond, train, key, name)
      return q[None], new_bn
    return jax.vmap(lambda p, b: q_fn(p, b, obs, action, mask, cond, train, key, name))(params, bn)

  def target_action(tp, tb, obs, mask, smooth_key, feats=None):
    """mu~(s') (from the target critic's features `feats` with shared_encoder), plus TD3's clipped
    Gaussian noise when target_noise > 0."""
    if shared:
      action = sub_policy(tp["actor"], feats, mask)[0]
    else:
      action, _ = policy(tp["actor"], tb["actor"], obs, mask, config.target_batch_stats)
    if config.target_noise <= 0:
      return action
    eps = config.target_noise * jax.random.normal(smooth_key, action.shape, action.dtype)
    return jnp.clip(action + jnp.clip(eps, -config.target_noise_clip, config.target_noise_clip), -1.0, 1.0)

  def critic_loss(critic_params, state, batch: Transition, mask, key, smooth_key=None, name="critic"):
    """TD loss of critic `name`; aux (new BN state, metrics, the critic's features of s behind
    stop_gradient with shared_encoder, else None)."""
    tp, tb = state.target_params, state.target_bn_state
    c_mask, key = critic_mask(mask, key, name)
    if shared:  # one extraction of s' serves the target action and its value
      next_feats, _ = critic.extract(tp[name], tb[name], batch.next_obs, config.target_batch_stats)
      next_a = target_action(tp, tb, batch.next_obs, mask, smooth_key, next_feats)
      next_q = critic_trunk(tp[name], next_feats, next_a, c_mask, mask)
      feats, new_bn = critic.extract(critic_params, state.bn_state[name], batch.obs, True)
      q = critic_trunk(critic_params, feats, batch.action, c_mask, mask, key)[None]
      feats = jax.lax.stop_gradient(feats)
    else:
      next_a = target_action(tp, tb, batch.next_obs, mask, smooth_key)
      next_q = jnp.min(
        q_all(tp[name], tb[name], batch.next_obs, next_a, c_mask, mask, config.target_batch_stats, name=name)[0], axis=0
      )
      q, new_bn = q_all(critic_params, state.bn_state[name], batch.obs, batch.action, c_mask, mask, True, key, name)
      feats = None
    y = jax.lax.stop_gradient(config.reward_scale * batch.reward + batch.discount * next_q)
    loss = common.weighted_mean(jnp.mean(jnp.square(q - y[None]), axis=0), batch.weight)
    return loss, (
      new_bn,
      dict(q_mean=common.weighted_mean(q[0], batch.weight), target_q_mean=common.weighted_mean(y, batch.weight)),
      feats,
    )

  def aux_term(actions, state, batch: Transition):
    target, best = aux_target(state, batch)
    return common.aux_loss(actions, target, batch.weight, config.aux_weight), best

  def aux_target(state, batch: Transition):
    """(mu~_{c*}(s) (B, A), c*): the target sub-policy that the target critic scores best."""
    tp, tb = state.target_params, state.target_bn_state
    b = batch.reward.shape[0]
    q_params = first(tp["critic"])
    if shared:  # one extraction of s by the target critic serves both
      feats = cfeats = shared_features(state, batch.obs, target=True)
    else:
      feats, _ = actor.extract(tp["actor"], tb["actor"], batch.obs, False)
      cfeats, _ = critic.extract(q_params, first(tb["critic"]), batch.obs, False)
    sub = jax.vmap(lambda m: sub_policy(tp["actor"], feats, m)[0])(common.all_config_masks(num_sensors, b))  # (N, B, A)
    fused = critic.fuse(cfeats, sensor_dropout.all_on(b, len(critic_sensors)))
    every = sensor_dropout.all_on(b, num_sensors)  # with config_critic: the value with every sensor
    q = jax.vmap(lambda a: critic.trunk(q_params, fused, common.with_condition(config, a, every))[0][:, 0])(
      sub
    )  # (N, B)
    return common.best_config_targets(sub, q, batch.weight, probs)

  def online_features(params, state, batch: Transition, feats):
    """With shared_encoder, the critic's features of s (train mode, behind stop_gradient): `feats`
    as critic_loss returned them, or extracted here when the caller has none."""
    if feats is None:
      feats = critic.extract(first(params["critic"]), first(state.bn_state["critic"]), batch.obs, True)[0]
    return jax.lax.stop_gradient(feats)

  def actor_loss(params, state, batch: Transition, mask, key, aux_on: bool = True, name="critic", feats=None):
    """Loss of the actor against critic `name`, whose parameters are behind stop_gradient. aux_on=False
    leaves the auxiliary loss out (a camera-free minibatch cannot score the camera's sub-policies).
    feats: with shared_encoder, the critic's features of s (critic_loss's), else None."""
    if config.sd_objective == "all":
      return actor_loss_all(params, state, batch, feats)
    critic_params = jax.lax.stop_gradient(first(params[name]))
    c_mask = critic_mask(mask, None, name)[0]
    if shared:
      feats = online_features(params, state, batch, feats)
      actions, pre = sub_policy(params["actor"], feats, mask, key)
      new_bn = state.bn_state["actor"]
      q = critic_trunk(critic_params, feats, actions, c_mask, mask)
    else:
      pre, new_bn = actor.apply(params["actor"], state.bn_state["actor"], batch.obs, mask, True, dropout_key=key)
      actions = jnp.tanh(pre)
      q, _ = q_fn(critic_params, first(state.bn_state[name]), batch.obs, actions, c_mask, mask, True, name=name)
    pg_loss = -common.weighted_mean(q, batch.weight)
    aux, best = (
      aux_term(actions, state, batch)
      if config.aux_weight > 0 and aux_on
      else (jnp.zeros(()), jnp.full((), -1, jnp.int32))
    )
    penalty = common.preact_penalty(pre, batch.weight, config.preact_reg)
    return pg_loss + aux + penalty, (new_bn, dict(actor_loss=pg_loss, aux_loss=aux, best_config=best))

  def actor_loss_all(params, state, batch: Transition, feats=None):
    """The actor's loss as the expectation over every configuration c_j with its p_j: one
    feature extraction of actor and critic (one in all with shared_encoder), N fused trunks
    (sd_objective='all')."""
    b = batch.reward.shape[0]
    critic_params = jax.lax.stop_gradient(first(params["critic"]))
    if shared:
      feats = cfeats = online_features(params, state, batch, feats)
      new_bn = state.bn_state["actor"]
    else:
      feats, new_bn = actor.extract(params["actor"], state.bn_state["actor"], batch.obs, True)
      cfeats, _ = critic.extract(critic_params, first(state.bn_state["critic"]), batch.obs, True)
    masks = common.all_config_masks(num_sensors, b)  # (N, B, M)
    pre = jax.vmap(lambda m: sub_policy(params["actor"], feats, m)[1])(masks)  # (N, B, A)
    actions = jnp.tanh(pre)
    q_of = lambda f, a, m: critic.trunk(critic_params, f, common.with_condition(config, a, m))[0][:, 0]
    if config.critic_dropout:  # the critic's fused state per configuration
      q = jax.vmap(q_of)(jax.vmap(lambda m: critic.fuse(cfeats, m))(masks), actions, masks)  # (N, B)
    else:  # every sensor on: one fused state serves every configuration's action
      all_on = sensor_dropout.all_on(b, len(critic_sensors))
      q = jax.vmap(q_of, in_axes=(None, 0, 0))(critic.fuse(cfeats, all_on), actions, masks)
    p = jnp.asarray(probs)
    per_config = jax.vmap(common.weighted_mean, in_axes=(0, None))
    pg_loss = -jnp.sum(p * per_config(q, batch.weight))
    penalty = jnp.sum(
      p * jax.vmap(common.preact_penalty, in_axes=(0, None, None))(pre, batch.weight, config.preact_reg)
    )
    aux, best = jnp.zeros(()), jnp.full((), -1, jnp.int32)
    if config.aux_weight > 0:
      target, best = aux_target(state, batch)
      aux = jnp.sum(
        p * jax.vmap(common.aux_loss, in_axes=(0, None, None, None))(actions, target, batch.weight, config.aux_weight)
      )
    return pg_loss + aux + penalty, (new_bn, dict(actor_loss=pg_loss, aux_loss=aux, best_config=best))

  def update(state: common.TrainState, batch: Transition, key: PRNGKey, config_probs=None, name="critic"):
    """One update of the actor and critic `name`; `config_probs` (N,) replaces P for the per-sample
    configurations. Given `config_probs` (a camera-free update), it steps and tracks only what its
    minibatch reaches: Adam is lazy and only changed entries move their targets, so the camera
    path keeps the pace of the full updates."""
    lazy = config_probs is not None
    start = state
    key_mask, key_drop = jax.random.split(key)
    key_smooth = None
    if config.target_noise > 0:  # static: the paper's configuration draws no smoothing noise
      key_drop, key_smooth = jax.random.split(key_drop)
    key_critic, key_actor = common.dropout_keys(key_drop, config, 2)
    if config_probs is None:
      mask = common.training_masks(key_mask, config, num_sensors, batch.reward.shape[0])
    else:
      mask = sensor_dropout.sample_masks(key_mask, config_probs, batch.reward.shape[0])
    (c_loss, (c_bn, c_metrics, feats)), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
      state.params[name], state, batch, mask, key_critic, key_smooth, name
    )
    c_params, c_opt, c_norm = common.adam_step(
      state.params[name],
      c_grads,
      state.opt_state[name],
      config.critic_lr,
      config.grad_clip,
      config.lr_decay_updates,
      lazy,
    )
    before = state
    state = dataclasses.replace(
      state,
      params={**state.params, name: c_params},
      opt_state={**state.opt_state, name: c_opt},
      bn_state={**state.bn_state, name: c_bn},
    )
    seen = before if config.simultaneous_updates else state  # the critic the actor's gradient uses
    (_, (a_bn, a_metrics)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
      seen.params, seen, batch, mask, key_actor, config_probs is None, name, feats
    )
    a_params, a_opt, a_norm = common.adam_step(
      state.params["actor"],
      a_grads["actor"],
      state.opt_state["actor"],
      config.actor_lr,
      config.grad_clip,
      config.lr_decay_updates,
      lazy,
    )
    state = dataclasses.replace(
      state,
      params=dict(state.params, actor=a_params),
      opt_state=dict(state.opt_state, actor=a_opt),
      bn_state=dict(state.bn_state, actor=a_bn),
      step=state.step + 1,
    )
    metrics = dict(critic_loss=c_loss, **c_metrics, **a_metrics, critic_grad_norm=c_norm, actor_grad_norm=a_norm)
    return common.update_targets(state, config.tau, start if lazy else None), metrics

  def act_batch(state: common.TrainState, obs, mask):
    if shared:
      return sub_policy(state.params["actor"], shared_features(state, obs, target=False), mask)[0]
    return policy(state.params["actor"], state.bn_state["actor"], obs, mask, False)[0]

  def q_value(state: common.TrainState, obs, action, mask):
    c_mask = critic_mask(mask, None)[0]
    params, bn = first(state.params["critic"]), first(state.bn_state["critic"])
    return q_fn(params, bn, obs, action, c_mask, mask, False)[0]

  def policy_features(state: common.TrainState, obs, mask):
    if shared:
      feats = shared_features(state, obs, target=False)
    else:
      feats, _ = actor.extract(state.params["actor"], state.bn_state["actor"], obs, False)
    fused = actor.fuse(feats, mask)
    return fused, actor.trunk(state.params["actor"], fused, mask=mask)[1]

  return common.Agent(
    init=lambda key: common.init_train_state(key, nets, lrs),
    act=lambda state, obs, mask: common.unbatched_act(act_batch, state, obs, mask),
    act_batch=act_batch,
    update=update,
    q_value=q_value,
    policy_features=policy_features,
    loss_fns=dict(critic=critic_loss, actor=actor_loss),
    config=config,
    sensors=actor.sensors,
    feature_widths=actor.feature_widths,
    update_camera_free=(lambda state, batch, key: update(state, batch, key, free_probs, free_name))
    if camera_free
    else None,
  )
