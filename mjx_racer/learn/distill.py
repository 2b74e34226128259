"""Distillation of the all-sensor policy into every Sensor Dropout sub-policy (beyond the paper).

After training, the policy with every sensor on is the teacher: a frozen copy of it labels
states drawn from the replay ring, and the online policy is trained, under a dropping
configuration c_i ~ P per sample, to reproduce those actions:

    L = mean_i || mu_{c_i}(s_i) - stopgrad(mu_teacher(s_i)) ||^2

in eval mode (the running batch-norm statistics the deployed policy uses), with Adam on the
policy network's parameters only. With a throttle expectile tau below 0.5 the accelerator's
error is weighted asymmetrically (2 (1 - tau) where the student's throttle is above the
teacher's, 2 tau where below), so that a student that cannot tell which of the teacher's
throttles a state calls for (the physical sensor alone does not see the next corner) learns a
lower one than their mean: an expectile instead of the mean, where the sensors left predict
the teacher exactly, the same action. This is the paper's auxiliary loss (section 4) with the
full-sensor policy as its fixed target and a supervised objective alone, so each sub-policy
learns to act as the teacher does from the sensors it has left. The ring holds the states that
every configuration's episodes visited while acting (one configuration per episode), so the
students are also taught how the teacher recovers from where they drift. With
TrainConfig.distill_rounds > 1 the students drive fresh episodes into the ring between rounds
(training.step.make_collect), so that later rounds label the states they reach themselves.

A configuration may have a teacher of its own instead (`teachers`): another policy that reads
only sensors the configuration keeps, such as a policy trained on the physical sensor alone. The
sub-policy of that configuration then learns to act as a policy of its own sensors does, where
the all-sensor teacher's actions ask for what its sensors cannot see (the speed for a corner the
physical sensor does not see coming).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from mjx_racer.learn import optim, replay, sensor_dropout
from mjx_racer.learn.agents import common
from mjx_racer.sim import spec
from mjx_racer.types import PRNGKey


def action_loss(error: jax.Array, throttle_expectile: float = 0.5) -> jax.Array:
  """(B,) distillation loss of action errors (B, 2), student minus teacher: the squared error,
  the accelerator's weighted 2 (1 - tau) above the teacher and 2 tau below (tau 0.5: the plain
  squared error)."""
  sq = jnp.square(error)
  if throttle_expectile != 0.5:  # static: the plain loss compiles as it always did
    accel = error[:, spec.ACCEL]
    weight = jnp.where(accel > 0, 2.0 * (1.0 - throttle_expectile), 2.0 * throttle_expectile)
    sq = sq.at[:, spec.ACCEL].multiply(weight)
  return jnp.sum(sq, axis=-1)


def make_distill(
  agent: common.Agent,
  probs,
  updates: int,
  batch_size: int,
  lr: float,
  throttle_expectile: float = 0.5,
  teachers: tuple = (),
) -> Callable:
  """distill(train_state, buffer, key, teacher_states=()) -> (train_state, loss (updates, N)):
  `updates` Adam steps of `batch_size` replay states each at rate `lr`, one configuration per
  state drawn from `probs` (N,), on action_loss with `throttle_expectile`. `loss[u, j]` is the
  mean squared action error of configuration j in update u (NaN where none was drawn). The
  teacher is the all-sensor policy of train_state as it comes in, except for the configurations
  of `teachers`: pairs (j, teacher_agent), where teacher_agent's sensors are ones configuration j
  keeps, and teacher_states[i] the train state of teachers[i]'s policy (all its sensors on). Only
  the policy network's parameters change; targets, batch-norm statistics, the critic and the
  optimiser state of training are left as they are."""
  if updates < 1 or batch_size < 1 or not lr > 0 or not 0 < throttle_expectile < 1:
    raise ValueError(
      "updates and batch_size must be >= 1, lr > 0 and throttle_expectile in (0, 1), got "
      f"{updates}, {batch_size}, {lr}, {throttle_expectile}"
    )
  name, num_sensors = agent.policy_net, len(agent.sensors)
  configs = sensor_dropout.dropping_configs(num_sensors)
  for index, teacher in teachers:
    check_teacher(agent, index, teacher)
  probs = jnp.asarray(probs)

  def targets(train_state, teacher_states, obs, index):
    """(B, 2) teacher actions: each state's configuration's teacher."""
    target = agent.act_batch(train_state, obs, sensor_dropout.all_on(batch_size, num_sensors))
    for (j, teacher), state in zip(teachers, teacher_states):
      own = teacher.act_batch(state, obs, sensor_dropout.all_on(batch_size, len(teacher.sensors)))
      target = jnp.where((index == j)[:, None], own, target)
    return jax.lax.stop_gradient(target)

  def distill(train_state: common.TrainState, buffer: replay.ReplayBuffer, key: PRNGKey, teacher_states=()):
    if len(teacher_states) != len(teachers):
      raise ValueError(f"{len(teachers)} configuration teachers need as many train states, got {len(teacher_states)}")

    def act(params, obs, mask):
      return agent.act_batch(dataclasses.replace(train_state, params={**train_state.params, name: params}), obs, mask)

    def loss_fn(params, obs, mask, target):
      error = act(params, obs, mask) - target  # (B, 2)
      return jnp.mean(action_loss(error, throttle_expectile)), jnp.sum(jnp.square(error), axis=-1)

    def distill_step(carry, key):
      params, opt = carry
      key_sample, key_mask = jax.random.split(key)
      obs = replay.sample(buffer, key_sample, batch_size).obs
      index = sensor_dropout.sample_config_indices(key_mask, probs, batch_size)
      target = targets(train_state, teacher_states, obs, index)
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


def check_teacher(agent: common.Agent, index: int, teacher: common.Agent) -> None:
  """ValueError unless configuration `index` of agent's sensors keeps every sensor of `teacher`
  and is not the all-sensor one (whose teacher is the policy itself)."""
  configs = sensor_dropout.dropping_configs(len(agent.sensors))
  if not 0 <= index < configs.shape[0] - 1:
    raise ValueError(
      f"a configuration teacher needs one of configurations 0..{configs.shape[0] - 2} of {agent.sensors} "
      f"(not the all-sensor one), got {index}"
    )
  kept = {s for s, on in zip(agent.sensors, configs[index]) if on}
  if not set(teacher.sensors) <= kept:
    raise ValueError(
      f"the teacher of {sensor_dropout.subset_name(configs[index], agent.sensors)} reads {'+'.join(teacher.sensors)}, "
      "which that configuration does not keep"
    )
