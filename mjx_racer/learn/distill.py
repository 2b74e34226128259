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
physical sensor does not see coming). With `teacher_rings` it also learns on that teacher run's
own replay ring, the states a policy of those sensors reaches, instead of the states the run's
faster policies reached; the sensors the configuration drops read zeros there, which its masked
sub-policy never sees.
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
  ring_steps: int = 0,
  frozen: tuple = (),
) -> Callable:
  """distill(train_state, buffer, key, teacher_states=(), teacher_rings=()) -> (train_state, loss (updates, N)):
  `updates` Adam steps of `batch_size` replay states each at rate `lr`, one configuration per
  state drawn from `probs` (N,), on action_loss with `throttle_expectile`. `loss[u, j]` is the
  mean squared action error of configuration j in update u (NaN where none was drawn). The
  teacher is the all-sensor policy of train_state as it comes in, except for the configurations
  of `teachers`: pairs (j, teacher_agent), where teacher_agent's sensors are ones configuration j
  keeps, and teacher_states[i] the train state of teachers[i]'s policy (all its sensors on).
  teacher_rings, when given, holds one replay ring per teacher (its own run's): configuration
  teachers[i][0]'s samples are then drawn from teacher_rings[i], every other one's from `buffer`;
  with ring_steps > 0 each step is followed by that many Adam steps on `batch_size` states of each
  ring alone, read with its teacher's sensors only (without a camera to encode they cost little),
  so that those configurations learn in more steps than the others at little more cost. Only
  the policy network's parameters change, less the feature extractors of the sensors in `frozen`
  (with "camera" no gradient runs back through the camera's convolutions, whose forward passes remain);
  targets, batch-norm statistics, the critic and the optimiser state of training are left as they
  are."""
  if updates < 1 or batch_size < 1 or not lr > 0 or not 0 < throttle_expectile < 1 or ring_steps < 0:
    raise ValueError(
      "updates and batch_size must be >= 1, lr > 0, throttle_expectile in (0, 1) and ring_steps >= 0, "
      f"got {updates}, {batch_size}, {lr}, {throttle_expectile}, {ring_steps}"
    )
  if ring_steps and not teachers:
    raise ValueError(f"ring_steps ({ring_steps}) needs configuration teachers, whose rings they step on")
  if not set(frozen) <= set(agent.sensors) - {"physical"}:
    raise ValueError(f"frozen names sensors with a feature extractor of {agent.sensors}, got {frozen}")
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

  def states(buffer, teacher_rings, key, index):
    """(B, ...) observations: `buffer`'s, those of each configuration with a ring of its own from it."""
    if not teacher_rings:  # one draw, as without configuration teachers
      return replay.sample(buffer, key, batch_size).obs
    keys = jax.random.split(key, 1 + len(teacher_rings))
    obs = replay.sample(buffer, keys[0], batch_size).obs
    for (j, _), ring, k in zip(teachers, teacher_rings, keys[1:]):
      theirs = replay.sample(ring, k, batch_size).obs
      for name, x in obs.items():
        own = theirs.get(name, 0)  # a sensor the teacher does not read: zeros, which the mask drops
        if name in theirs and own.shape != x.shape:
          raise ValueError(f"the teacher ring's {name} observations are {own.shape[1:]}, this run's {x.shape[1:]}")
        obs = {**obs, name: jnp.where((index == j).reshape((-1,) + (1,) * (x.ndim - 1)), own, x).astype(x.dtype)}
    return obs

  def distill(
    train_state: common.TrainState, buffer: replay.ReplayBuffer, key: PRNGKey, teacher_states=(), teacher_rings=()
  ):
    rings_ok = len(teacher_rings) == len(teachers) or not (teacher_rings or ring_steps)
    if len(teacher_states) != len(teachers) or not rings_ok:
      raise ValueError(
        f"{len(teachers)} configuration teachers need as many train states (and rings, if any; "
        f"ring_steps needs them), got {len(teacher_states)} (and {len(teacher_rings)})"
      )

    if not set(frozen) <= set(train_state.params[name]):
      raise ValueError(
        f"frozen {frozen}: the {name} network holds no extractor of its own for some (a shared encoder?)"
      )
    fixed = {s: train_state.params[name][s] for s in frozen}  # left as they are: no gradient reaches them

    def act(params, obs, mask):
      policy = {**params, **fixed}
      return agent.act_batch(dataclasses.replace(train_state, params={**train_state.params, name: policy}), obs, mask)

    def loss_fn(params, obs, mask, target):
      error = act(params, obs, mask) - target  # (B, 2)
      return jnp.mean(action_loss(error, throttle_expectile)), jnp.sum(jnp.square(error), axis=-1)

    def ring_loss(params, key):
      """The summed loss over the ring teachers of `batch_size` states of each one's ring (its
      sensors only), each under its configuration's mask."""
      total = 0.0
      for ((j, teacher), state, ring), k in zip(
        zip(teachers, teacher_states, teacher_rings), jax.random.split(key, len(teachers))
      ):
        obs = replay.sample(ring, k, batch_size).obs
        target = teacher.act_batch(state, obs, sensor_dropout.all_on(batch_size, len(teacher.sensors)))
        mask = jnp.broadcast_to(jnp.asarray(configs)[j], (batch_size, num_sensors))
        total += jnp.mean(action_loss(act(params, obs, mask) - jax.lax.stop_gradient(target), throttle_expectile))
      return total

    def ring_step(carry, key):
      params, opt = carry
      params, opt, _ = common.adam_step(params, jax.grad(ring_loss)(params, key), opt, lr)
      return (params, opt), None

    def distill_step(carry, key):
      params, opt = carry
      if ring_steps:  # static: without them the keys are split as they always were
        key, key_ring = jax.random.split(key)
      key_sample, key_mask = jax.random.split(key)
      index = sensor_dropout.sample_config_indices(key_mask, probs, batch_size)
      obs = states(buffer, teacher_rings, key_sample, index)
      target = targets(train_state, teacher_states, obs, index)
      mask = jnp.asarray(configs)[index]
      (_, sq), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, obs, mask, target)
      params, opt, _ = common.adam_step(params, grads, opt, lr)
      if ring_steps:
        (params, opt), _ = jax.lax.scan(ring_step, (params, opt), jax.random.split(key_ring, ring_steps))
      onehot = jax.nn.one_hot(index, configs.shape[0])  # (B, N)
      per_config = (sq @ onehot) / jnp.sum(onehot, axis=0)
      return (params, opt), per_config

    learned = {k: v for k, v in train_state.params[name].items() if k not in frozen}
    start = (learned, optim.adam(lr).init(learned))
    (params, _), loss = jax.lax.scan(distill_step, start, jax.random.split(key, updates))
    return dataclasses.replace(train_state, params={**train_state.params, name: {**params, **fixed}}), loss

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
