"""Configuration teachers: other runs' policies that teach one Sensor Dropout sub-policy each in
the distillation (TrainConfig.distill_config_teachers, learn.distill.make_distill's `teachers`).

Host code: it reads the teacher runs' records and checkpoints. teacher_agents gives what the
distillation compiles (each configuration's index and the teacher's agent), teacher_states the
seeds' train states it runs on, stacked on a leading seed axis as the carry's are.
"""

from __future__ import annotations

import jax
import numpy as np

from mjx_racer.learn import agents, sensor_dropout
from mjx_racer.training import config as config_lib, run_folder


def teacher_agents(config: config_lib.TrainConfig) -> tuple:
  """((configuration index, teacher Agent), ...) of config.distill_config_teachers; ValueError
  for a teacher folder that is not a run, has another number of seeds than config, or reads a
  sensor its configuration drops."""
  configs, out = sensor_dropout.dropping_configs(len(config.sensors)), []
  for text in config.distill_config_teachers:
    subset, run, _ = config_lib.parse_config_teacher(text)
    teacher, _, _ = run_folder.read_run(run)
    if teacher.seeds != config.seeds:
      raise ValueError(f"{run}: a teacher run needs the run's seed count ({config.seeds}), it has {teacher.seeds}")
    if not set(teacher.sensors) <= set(subset):
      raise ValueError(
        f"{run} reads {'+'.join(teacher.sensors)}, which the configuration {'+'.join(subset)} does not keep"
      )
    mask = [s in subset for s in config.sensors]
    index = next(j for j, row in enumerate(configs) if list(row) == mask)
    out.append((index, agents.make_agent(teacher.agent, teacher.sensors)))
  return tuple(out)


def teacher_states(config: config_lib.TrainConfig) -> tuple:
  """The train states of config.distill_config_teachers (each its seeds' stacked, NumPy), in
  teacher_agents' order; ValueError for a missing or damaged checkpoint."""
  from mjx_racer.evaluation.policy import load_policy  # evaluation builds on training

  states = []
  for text in config.distill_config_teachers:
    _, run, which = config_lib.parse_config_teacher(text)
    seeds = [load_policy(run, seed=k, which=which).train_state for k in range(config.seeds)]
    states.append(jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(a) for a in x]), *seeds))
  return tuple(states)


def describe(config: config_lib.TrainConfig) -> dict:
  """{configuration index: its teacher, RUN[:best]} for the distillation's report."""
  return {
    index: text.partition("=")[2] for (index, _), text in zip(teacher_agents(config), config.distill_config_teachers)
  }
