"""Distillation of the all-sensor policy into every Sensor Dropout sub-policy (beyond the paper).

After training, the policy with every sensor on is the teacher: a frozen copy of it labels
states drawn from the replay ring, and the online policy is trained, under a dropping
configuration c_i ~ P per sample, to reproduce those actions:

    L = mean_i || mu_{c_i}(s_i) - stopgrad(mu_teacher(s_i)) ||^2

in eval mode (the running batch-norm statistics the deployed policy uses), with Adam on the
policy network's parameters only. This is the paper's auxiliary loss (section 4) with the
full-sensor policy as its fixed target and a supervised objective alone, so each sub-policy
learns to act as the teacher does from the sensors it has left. The ring holds the states that
every configuration's episodes visited while acting (one configuration per episode), so the
students are also taught how the teacher recovers from where they drift. With
TrainConfig.distill_rounds > 1 the students drive fresh episodes into the ring between rounds
(training.step.make_collect), so that later rounds label the states they reach themselves.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from mjx_racer.learn import optim, replay, sensor_dropout
from mjx_racer.learn.agents import common
from mjx_racer.types import PRNGKey


def make_distill(agent: common.Agent, probs, updates: int, batch_size: int, lr: float) -> Callable:
  """distill(train_state, buffer, key) -> (train_state, loss (updates, N)): `updates` Adam steps
  of `batch_size` replay states each at rate `lr`, one configuration per state drawn from `probs`
  (N,). `loss[u, j]` is the mean squared action error of configuration j in update u (NaN where
  none was drawn). The teacher is the all-sensor policy of train_state as it comes in. Only the
  policy network's parameters change; targets, batch-norm statistics, the critic and the
  optimiser state of training are left as they are."""
  if updates < 1 or batch_size < 1 or not lr > 0:
    raise ValueError(f"updates and batch_size must be >= 1 and lr > 0, got {updates}, {batch_size}, {lr}")
  name, num_sensors = agent.policy_net, len(agent.sensors)
  configs = sensor_dropout.dropping_configs(num_sensors)
  probs = jnp.asarray(probs)

  def distill(train_state: common.TrainState, buffer: replay.ReplayBuffer, key: PRNGKey):
    def act(params, obs, mask):
      return agent.act_batch(dataclasses.replace(train_state, params={**train_state.params, name: params}), obs, mask)

    def loss_fn(params, obs, mask, target):
      sq = jnp.sum(jnp.square(act(params, obs, mask) - target), axis=-1)  # (B,)
      return jnp.mean(sq), sq

    def distill_step(carry, key):
      params, opt = carry
      key_sample, key_mask = jax.random.split(key)
      obs = replay.sample(buffer, key_sample, batch_size).obs
      target = jax.lax.stop_gradient(agent.act_batch(train_state, obs, sensor_dropout.all_on(batch_size, num_sensors)))
      index = sensor_dropout.sample_config_indices(key_mask, probs, batch_size)
      mask = jnp.asarray(configs)[index]
      (_, sq), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, obs, mask, target)
      params, opt, _ = common.adam_step(params, grads, opt, lr)
      onehot = jax.nn.one_hot(index, configs.shape[0])  # (B, N)
      per_config = (sq @ onehot) / jnp.sum(onehot, axis=0)
      return (params, opt), per_config

    start = (train_state.params[name], optim.adam(lr).init(train_state.params[name]))
    (params, _), loss = jax.lax.scan(distill_step, start, jax.random.split(key, updates))
    return dataclasses.replace(train_state, params={**train_state.params, name: params}), loss

  return distill
