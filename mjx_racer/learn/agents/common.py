"""Code shared by the DDPG and NAF agents: config, train state, masks and loss helpers."""

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import networks, optim, sensor_dropout
from mjx_racer.sim import spec
from mjx_racer.types import Params, PRNGKey

SD_OBJECTIVES = ("sampled", "all")
"""AgentConfig.sd_objective values."""


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  """Network and loss hyper-parameters (supplementary "Network Architecture" defaults); the minibatch
  size, the discount and the n-step returns are the training loop's (training.config.TrainConfig)."""

  algo: str = "ddpg"
  """'ddpg' (actor-critic) or 'naf' (normalized advantage functions)."""
  tau: float = 1e-3
  """Polyak rate of the target networks (DDPG paper value)."""
  actor_lr: float = 1e-4
  """Adam rate of the DDPG actor / the NAF mu network."""
  critic_lr: float = 1e-3
  """Adam rate of the DDPG critic / the NAF V-and-L network."""
  lr_decay_updates: int = 0
  """Beyond the paper: every network's Adam rate falls linearly from its value to 0 over this many
  updates (update t is scaled by max(0, 1 - (t - 1) / lr_decay_updates)), so that late in a run the
  policy and the critic settle instead of drifting; 0 = constant rates (the paper's)."""
  simultaneous_updates: bool = False
  """DDPG only, beyond the paper: the actor's gradient comes from the critic as it was before this
  update's critic step, as in OpenAI Baselines' DDPG and brax's SAC, instead of from the critic
  just updated (TD3's order, the default). The two gradients then do not depend on each other,
  so XLA can compute them at the same time."""
  hidden: int = 200
  """Units in each of the two fully connected relu layers."""
  dropout: str = "none"
  """'none', 'standard' (Dropout on the fused state) or 'sensor' (Sensor Dropout)."""
  fusion: str = "paper"
  """How the sensor blocks join the fused state (sensor_dropout.block_scales): 'paper' = the
  paper's rescaling alpha_c on the blocks as they are, physical divided by fixed constants;
  'balanced' = every block batch-normalised (physical too) and weighted to the same squared
  norm, rescaled so that the fused norm is the same in every dropping configuration."""
  sd_objective: str = "sampled"
  """DDPG only: how the actor's Sensor Dropout loss covers the dropping configurations.
  'sampled' = the paper's: one configuration c_i ~ P per minibatch sample. 'all' = the
  expectation over P itself: every sample trains every sub-policy, sum_j p_j Q(s_i, mu_{c_j}(s_i)).
  The sensor features of s_i are computed once and only the fused trunk runs per
  configuration, so 'all' gives each sub-policy the whole minibatch (7x the samples for three
  sensors) for about the cost of one more forward pass of the trunks."""
  dropout_probs: tuple | None = None
  """Sensor Dropout configuration probabilities (see sensor_dropout.config_probs); None = uniform."""
  standard_dropout_rate: float = 0.5
  """Drop rate of the 'standard' baseline."""
  critic_dropout: bool = False
  """Drop sensors (or units, for 'standard') in the critic (NAF: the V-and-L network) too.
  False: only the policy's sub-policies are dropped and the critic always sees every
  sensor, as the auxiliary loss already uses it: each sub-policy mu_c is trained to
  maximise one well-informed Q(s, a). True: the critic gets the same per-sample mask."""
  critic_sensors: tuple | None = None
  """Beyond the paper: the sensors the critic sees (canonical order, a subset of the policy's);
  None = the policy's. With ('physical', 'laser') the critic is an MLP on the low-dimensional
  state: it costs no convolution, and it can learn from minibatches without camera frames
  (TrainConfig.camera_free_updates). The critic is used in training only; the policy keeps
  every sensor."""
  free_critic: bool = False
  """DDPG only, beyond the paper: a second critic, on every sensor but the camera, that the
  camera-free updates (TrainConfig.camera_free_updates) train and that the camera-less
  sub-policies maximise there; the full updates keep the critic with every sensor
  (critic_sensors None). The camera's sub-policies thus learn from a critic that sees the camera,
  and the camera-less ones from many cheap samples per env step. False = one critic."""
  split_trunk: bool = False
  """DDPG with dropout='sensor' and the camera, beyond the paper: the actor keeps one feature
  extractor per sensor but two trunks (networks.make_network's split_on='camera'), one for the
  configurations with the camera and one for those without, so that the updates of one group
  (above all the camera-free updates' many samples) do not move the other's fully connected
  layers. False = one trunk, as in the paper."""
  mask_input: bool = False
  """Beyond the paper, with dropout='sensor': the policy network reads the dropping mask (one
  value per sensor, 1 = on) beside the fused state, so that its trunk can tell a sensor that is
  off from one whose zero-mean features read their average, both zeros in the fused state.
  False = the paper's fused state alone."""
  config_critic: bool = False
  """Beyond the paper, with dropout='sensor': the critic (NAF: the V-and-L network) reads the
  sample's dropping configuration (its mask, beside the action at the second layer), and its
  Bellman target follows that configuration's sub-policy, so that Q(s, a, c) is the value of
  driving on with mu_c alone. Each sub-policy then maximises its own value instead of the value of
  a policy that sees every sensor after this step: a sub-policy that cannot see a corner coming
  learns what its own continuation can drive. The auxiliary loss scores the sub-policies with
  every sensor's value. False = one critic value for every configuration (the paper's)."""
  shared_encoder: bool = False
  """DDPG only, beyond the paper: the actor has no feature extractors of its own; it reads the
  critic's, behind stop_gradient, so that only the critic's loss trains them (as in SAC-AE and
  DrQ, Yarats et al. 2021), and the target actor reads the target critic's. One update then runs
  each sample's camera through 2 forward passes and 1 backward pass instead of 5 and 2: the
  online critic's features on s serve the critic's and the actor's losses, the target critic's
  on s' serve the target action and its value. False = separate extractors (the paper's)."""
  aux_weight: float = 0.0
  """lambda of the auxiliary loss (section 4); 0 disables it. Needs dropout='sensor'."""
  bn_momentum: float = 0.99
  """Batch-norm running-statistics momentum."""
  reward_scale: float = 1.0
  """Rewards are multiplied by this in the Bellman target."""
  naf_min_diag: float = 1e-3
  """Added to the sigmoid diagonal of NAF's L so that P = L L^T is positive definite."""
  head_init_scale: float = 3e-3
  """Output layers start in U(-scale, scale)."""
  grad_clip: float = 0.0
  """Each network's gradients are clipped to this global L2 norm before Adam; 0 = off."""
  twin_critic: bool = False
  """DDPG only, beyond the paper: clipped double Q (TD3, Fujimoto et al. 2018). Two critics with
  their own parameters learn the same target, the smaller of their two target values; the actor
  and the auxiliary loss use the first. Off = the paper's single critic."""
  target_noise: float = 0.0
  """DDPG only, beyond the paper: target policy smoothing (TD3). Gaussian noise of this std,
  clipped to +-target_noise_clip, is added to the target action mu~(s') in the critic's target
  (then clipped to [-1, 1]); 0 = off."""
  target_noise_clip: float = 0.5
  """Bound of the target-smoothing noise (TD3's c)."""
  target_batch_stats: bool = False
  """Beyond the paper: the networks of the Bellman target (DDPG: target actor and critic; NAF: target
  V) normalise the next-state minibatch with its own batch-norm statistics, as the online critic
  does with its minibatch, instead of their running averages. Q(s, a) and its target y then use
  the same normalisation. False = running statistics (the paper's networks in eval mode)."""
  preact_reg: float = 1e-3
  """Weight of mean ||z||^2 on the policy's pre-tanh output z in the actor (NAF: mu) loss.
  Adam moves a saturated tanh policy nowhere (its gradient vanishes); the penalty pulls it
  back, so that steering and throttle do not stick at +-1 early in training. 0 disables it."""

  def validate(self, num_sensors: int = 3) -> "AgentConfig":
    """Raises ValueError naming the bad field; returns self."""
    if self.algo not in ("ddpg", "naf"):
      raise ValueError(f"algo must be 'ddpg' or 'naf', got {self.algo!r}")
    if self.fusion not in sensor_dropout.FUSIONS:
      raise ValueError(f"fusion must be one of {', '.join(sensor_dropout.FUSIONS)}, got {self.fusion!r}")
    if self.sd_objective not in SD_OBJECTIVES:
      raise ValueError(f"sd_objective must be one of {', '.join(SD_OBJECTIVES)}, got {self.sd_objective!r}")
    if self.sd_objective == "all" and (self.algo != "ddpg" or self.dropout != "sensor"):
      raise ValueError(
        "sd_objective='all' is the DDPG actor's loss over every Sensor Dropout configuration; it "
        f"needs algo='ddpg' and dropout='sensor', got algo={self.algo!r}, dropout={self.dropout!r}"
      )
    if self.dropout not in ("none", "standard", "sensor"):
      raise ValueError(f"dropout must be 'none', 'standard' or 'sensor', got {self.dropout!r}")
    if not 0 <= self.tau <= 1:
      raise ValueError(f"tau must be in [0, 1], got {self.tau}")
    for name in ("actor_lr", "critic_lr", "reward_scale", "naf_min_diag", "head_init_scale"):
      if not getattr(self, name) > 0:
        raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
    if not (
      isinstance(self.lr_decay_updates, int)
      and not isinstance(self.lr_decay_updates, bool)
      and self.lr_decay_updates >= 0
    ):
      raise ValueError(f"lr_decay_updates must be an int >= 0, got {self.lr_decay_updates!r}")
    if int(self.hidden) < 1:
      raise ValueError(f"hidden must be >= 1, got {self.hidden}")
    if not 0 <= self.standard_dropout_rate < 1:
      raise ValueError(f"standard_dropout_rate must be in [0, 1), got {self.standard_dropout_rate}")
    if not 0 <= self.bn_momentum < 1:
      raise ValueError(f"bn_momentum must be in [0, 1), got {self.bn_momentum}")
    if not isinstance(self.critic_dropout, bool):
      raise ValueError(f"critic_dropout must be True or False, got {self.critic_dropout!r}")
    if self.critic_sensors is not None:
      try:
        spec.check_sensors(self.critic_sensors)
      except ValueError as e:
        raise ValueError(f"critic_sensors: {e}") from None
      if self.algo != "ddpg" or self.critic_dropout:
        raise ValueError(
          "critic_sensors is the DDPG critic's own sensor set; it needs algo='ddpg' and critic_dropout=False, "
          f"got algo={self.algo!r}, critic_dropout={self.critic_dropout}"
        )
    if not isinstance(self.free_critic, bool):
      raise ValueError(f"free_critic must be True or False, got {self.free_critic!r}")
    if self.free_critic and (self.algo != "ddpg" or self.dropout != "sensor" or self.critic_sensors is not None):
      raise ValueError(
        "free_critic is a second DDPG critic for the camera-free updates; it needs algo='ddpg', "
        f"dropout='sensor' and critic_sensors None, got algo={self.algo!r}, dropout={self.dropout!r}, "
        f"critic_sensors={self.critic_sensors}"
      )
    if not isinstance(self.split_trunk, bool):
      raise ValueError(f"split_trunk must be True or False, got {self.split_trunk!r}")
    if self.split_trunk and (self.algo != "ddpg" or self.dropout != "sensor"):
      raise ValueError(
        f"split_trunk splits a DDPG actor by the camera's mask; it needs algo='ddpg' and dropout='sensor', "
        f"got algo={self.algo!r}, dropout={self.dropout!r}"
      )
    if not isinstance(self.mask_input, bool):
      raise ValueError(f"mask_input must be True or False, got {self.mask_input!r}")
    if self.mask_input and self.dropout != "sensor":
      raise ValueError(
        f"mask_input feeds the Sensor Dropout mask to the policy; it needs dropout='sensor', got {self.dropout!r}"
      )
    if not isinstance(self.config_critic, bool):
      raise ValueError(f"config_critic must be True or False, got {self.config_critic!r}")
    if self.config_critic and self.dropout != "sensor":
      raise ValueError(
        "config_critic conditions the critic on the Sensor Dropout configuration; it needs dropout='sensor', "
        f"got {self.dropout!r}"
      )
    if not isinstance(self.shared_encoder, bool):
      raise ValueError(f"shared_encoder must be True or False, got {self.shared_encoder!r}")
    if self.shared_encoder and (
      self.algo != "ddpg" or self.twin_critic or self.free_critic or self.critic_sensors is not None
    ):
      raise ValueError(
        "shared_encoder gives the DDPG actor the extractors of its one critic, which must see every sensor; it "
        f"needs algo='ddpg', no twin_critic, free_critic or critic_sensors, got algo={self.algo!r}, "
        f"twin_critic={self.twin_critic!r}, free_critic={self.free_critic!r}, critic_sensors={self.critic_sensors!r}"
      )
    if self.aux_weight < 0:
      raise ValueError(f"aux_weight must be >= 0, got {self.aux_weight}")
    if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
      raise ValueError(f"grad_clip must be a finite number >= 0, got {self.grad_clip}")
    if not isinstance(self.target_batch_stats, bool):
      raise ValueError(f"target_batch_stats must be True or False, got {self.target_batch_stats!r}")
    if not isinstance(self.simultaneous_updates, bool):
      raise ValueError(f"simultaneous_updates must be True or False, got {self.simultaneous_updates!r}")
    if self.algo == "naf" and self.simultaneous_updates:
      raise ValueError(
        "simultaneous_updates is a DDPG option (the actor's and the critic's steps); NAF "
        "makes one step of all its networks"
      )
    if not isinstance(self.twin_critic, bool):
      raise ValueError(f"twin_critic must be True or False, got {self.twin_critic!r}")
    if not (math.isfinite(self.target_noise) and self.target_noise >= 0):
      raise ValueError(f"target_noise must be a finite number >= 0, got {self.target_noise}")
    if not (math.isfinite(self.target_noise_clip) and self.target_noise_clip > 0):
      raise ValueError(f"target_noise_clip must be a finite number > 0, got {self.target_noise_clip}")
    if self.algo == "naf" and (self.twin_critic or self.target_noise > 0):
      raise ValueError(
        "twin_critic and target_noise are DDPG options (TD3's critic); NAF has no "
        f"separate critic, got twin_critic={self.twin_critic}, target_noise={self.target_noise}"
      )
    if not self.preact_reg >= 0:
      raise ValueError(f"preact_reg must be >= 0, got {self.preact_reg}")
    if self.aux_weight > 0 and self.dropout != "sensor":
      raise ValueError(
        "aux_weight > 0 needs dropout='sensor': the auxiliary loss aligns "
        f"Sensor Dropout sub-policies, got dropout={self.dropout!r}"
      )
    if self.dropout_probs is not None and self.dropout != "sensor":
      raise ValueError(f"dropout_probs is only used with dropout='sensor', got {self.dropout!r}")
    sensor_dropout.config_probs(num_sensors, self.dropout_probs)
    return self


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
  """Everything an agent update changes.

  Attributes:
    params: {network name: params}, e.g. {"actor", "critic"} or {"mu", "value"}.
    target_params: Polyak-averaged copy of `params`.
    opt_state: {network name: optim.AdamState}.
    bn_state: {network name: batch-norm running statistics}.
    target_bn_state: Polyak-averaged copy of `bn_state`.
    step: () int32 number of updates done.
  """

  params: dict
  target_params: dict
  opt_state: dict
  bn_state: dict
  target_bn_state: dict
  step: jax.Array


@dataclasses.dataclass(frozen=True)
class Agent:
  """An agent as pure closures (built by agents.make_agent).

  Attributes:
    init: key -> TrainState.
    act: (train_state, obs, mask) -> (2,) deterministic action; obs is ONE
      unbatched obs dict, mask (M,) bool.
    act_batch: (train_state, obs, mask) -> (B, 2); batched obs, mask (B, M).
    update: (train_state, batch: replay.Transition, key) -> (train_state, metrics).
    update_camera_free: the same for a minibatch without camera frames: it trains the critic
      (or the free critic) and the sub-policies that do not use the camera; None unless the agent
      has a camera-free critic (DDPG with Sensor Dropout, and critic_sensors without 'camera' or
      free_critic).
    q_value: (train_state, obs, action, mask) -> (B,) online Q in eval mode.
    policy_features: (train_state, obs, mask) -> (fused (B, sum K), last hidden (B, H))
      of the policy network (actor / mu) in eval mode.
    loss_fns: named pure loss functions, for tests and analysis.
    config: the validated AgentConfig.
    sensors: sensor names in canonical order.
    feature_widths: K_i of each sensor block.
    policy_net: the name in TrainState.params of the network `act_batch` differentiates through
      to its actions ("actor" for DDPG, "mu" for NAF).
  """

  init: Callable
  act: Callable
  act_batch: Callable
  update: Callable
  q_value: Callable
  policy_features: Callable
  loss_fns: dict
  config: AgentConfig
  sensors: tuple
  feature_widths: tuple
  update_camera_free: Callable | None = None
  policy_net: str = "actor"


@dataclasses.dataclass(frozen=True)
class NetInit:
  """Anything init_train_state can initialise: init(key) -> (params, bn_state)."""

  init: Callable


def make_policy_net(config: AgentConfig, sensors):
  """The policy's network mu(s) (DDPG's actor, NAF's mu): split on the camera with split_trunk, the
  mask beside the fused state with mask_input."""
  split_on = "camera" if config.split_trunk else None
  return make_net(
    config,
    sensors,
    spec.ACTION_SIZE,
    split_on=split_on,
    mask_input=config.mask_input,
    extractors=not config.shared_encoder,
  )


def make_net(
  config: AgentConfig, sensors, head_size: int, extra_size: int = 0, split_on=None, mask_input=False, extractors=True
):
  """A networks.Network with the config's sizes, BN momentum and dropout rate (split_on, mask_input,
  extractors: networks.make_network's)."""
  rate = config.standard_dropout_rate if config.dropout == "standard" else 0.0
  return networks.make_network(
    sensors,
    head_size,
    extra_size,
    config.hidden,
    config.bn_momentum,
    rate,
    config.head_init_scale,
    fusion=config.fusion,
    split_on=split_on,
    mask_input=mask_input,
    extractors=extractors,
  )


def init_train_state(key: PRNGKey, nets: dict, lrs: dict) -> TrainState:
  """Initial TrainState; targets start as exact copies of the online networks.

  Args:
    key: PRNG key.
    nets: {name: networks.Network or NetInit} (only `.init` is used).
    lrs: {name: learning rate}.
  """
  keys = dict(zip(nets, jax.random.split(key, len(nets))))
  params, bn_state = {}, {}
  for name, net in nets.items():
    params[name], bn_state[name] = net.init(keys[name])
  opt_state = {name: optim.adam(lrs[name]).init(params[name]) for name in nets}
  return TrainState(
    params=params,
    target_params=params,
    opt_state=opt_state,
    bn_state=bn_state,
    target_bn_state=bn_state,
    step=jnp.zeros((), jnp.int32),
  )


def adam_step(
  params: Params, grads: Params, opt_state, lr: float, clip: float = 0.0, decay_updates: int = 0, lazy: bool = False
):
  """One Adam step on grads clipped to global norm `clip` (0 = no clipping), at rate `lr` decayed
  linearly to 0 over `decay_updates` updates (0 = constant, AgentConfig.lr_decay_updates); returns
  (new params, new optimizer state, the gradient's global norm before clipping). `lazy`: entries
  with exactly zero gradient keep their value and moments (optim.lazy_where_zero)."""
  norm = optim.global_norm(grads)
  clipped = optim.clip_by_global_norm(grads, clip, norm)
  updates, new_state = optim.adam(lr).update(clipped, opt_state)
  if lazy:  # static
    updates, new_state = optim.lazy_where_zero(clipped, updates, new_state, opt_state)
  if decay_updates:  # static: constant rates add no operation
    scale = jnp.maximum(0.0, 1.0 - (new_state.count - 1).astype(jnp.float32) / decay_updates)
    updates = jax.tree_util.tree_map(lambda u: u * scale, updates)
  return optim.apply_updates(params, updates), new_state, norm


def update_targets(state: TrainState, tau: float, before: TrainState | None = None) -> TrainState:
  """Polyak update of target params and target batch-norm statistics; with `before` (the state
  the update started from), only the entries that the update changed move their targets."""
  params, bn = (None, None) if before is None else (before.params, before.bn_state)
  return dataclasses.replace(
    state,
    target_params=optim.polyak(state.target_params, state.params, tau, params),
    target_bn_state=optim.polyak(state.target_bn_state, state.bn_state, tau, bn),
  )


def training_masks(key: PRNGKey, config: AgentConfig, num_sensors: int, batch: int) -> jax.Array:
  """Per-sample masks for an update: sampled configurations for 'sensor', else all on.

  Returns:
    (B, M) bool.
  """
  if config.dropout != "sensor":
    return sensor_dropout.all_on(batch, num_sensors)
  probs = sensor_dropout.config_probs(num_sensors, config.dropout_probs)
  return sensor_dropout.sample_masks(key, probs, batch)


def condition_size(config: AgentConfig, num_sensors: int) -> int:
  """Width of the configuration the critic reads beside the action: M with config_critic, else 0."""
  return num_sensors if config.config_critic else 0


def with_condition(config: AgentConfig, extra: jax.Array | None, mask: jax.Array) -> jax.Array | None:
  """What joins the critic after its first layer: `extra` (the action, or None) followed by the
  configuration's mask (B, M) as floats with config_critic, else `extra` alone."""
  if not config.config_critic:
    return extra
  cond = mask.astype(jnp.float32)
  return cond if extra is None else jnp.concatenate([extra, cond.astype(extra.dtype)], axis=-1)


def critic_inputs(config: AgentConfig, mask: jax.Array, key):
  """(mask, dropout key) the critic / value network gets: the policy's, or all on and None."""
  if config.critic_dropout:
    return mask, key
  return jnp.ones_like(mask), None


def dropout_keys(key: PRNGKey, config: AgentConfig, count: int) -> list:
  """`count` keys for standard Dropout, or Nones when it is not used."""
  if config.dropout != "standard":
    return [None] * count
  return list(jax.random.split(key, count))


def preact_penalty(pre: jax.Array, weight: jax.Array, coef: float) -> jax.Array:
  """coef * weighted mean over the batch of ||pre||^2 (pre: (B, A) pre-tanh policy outputs)."""
  return coef * weighted_mean(jnp.sum(jnp.square(pre), axis=-1), weight)


def weighted_mean(x: jax.Array, weight: jax.Array) -> jax.Array:
  """sum(w x) / max(sum(w), 1) over the batch; w = 0 removes a sample."""
  return jnp.sum(weight * x) / jnp.maximum(jnp.sum(weight), 1.0)


def best_config_targets(
  actions: jax.Array, q: jax.Array, weight: jax.Array, probs: np.ndarray
) -> tuple[jax.Array, jax.Array]:
  """c* of the auxiliary loss: the configuration whose target sub-policy scores best.

  Args:
    actions: (N, B, A) target sub-policy actions mu~_{c_j}(s_i), every configuration.
    q: (N, B) target Q~(s_i, mu~_{c_j}(s_i)).
    weight: (B,) sample weights.
    probs: (N,) configuration probabilities; only configurations with p_j > 0
      (c_j ~ P in the paper) compete.

  Returns:
    (target actions (B, A) with stop_gradient, c* index ()).
  """
  score = jnp.sum(q * weight[None, :], axis=1)  # (N,)
  score = jnp.where(jnp.asarray(probs) > 0, score, -jnp.inf)
  best = jnp.argmax(score)
  return jax.lax.stop_gradient(actions[best]), best


def aux_loss(online_actions: jax.Array, target_actions: jax.Array, weight: jax.Array, aux_weight: float) -> jax.Array:
  """L_aux = lambda * mean_i ||mu_{c_j}(s_i) - stopgrad(mu~_{c*}(s_i))||^2 (section 4).

  A weighted MEAN over the batch replaces the paper's sum (the weight of the term
  then does not depend on the batch size); squared error is summed over actions.
  """
  sq = jnp.sum(jnp.square(online_actions - jax.lax.stop_gradient(target_actions)), axis=-1)
  return aux_weight * weighted_mean(sq, weight)


def all_config_masks(num_sensors: int, batch: int) -> jax.Array:
  """(N, B, M) masks: every dropping configuration broadcast over the batch."""
  table = jnp.asarray(sensor_dropout.dropping_configs(num_sensors))
  return jnp.broadcast_to(table[:, None, :], (table.shape[0], batch, num_sensors))


def unbatched_act(act_batch: Callable, state: TrainState, obs, mask) -> jax.Array:
  """act_batch on ONE unbatched obs dict and an (M,) mask; returns (A,)."""
  obs = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], dict(obs))
  return act_batch(state, obs, jnp.asarray(mask)[None])[0]
