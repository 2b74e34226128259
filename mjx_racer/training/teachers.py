"""Configuration teachers: other runs' policies that teach one Sensor Dropout sub-policy each in
the distillation (TrainConfig.distill_config_teachers, learn.distill.make_distill's `teachers`).

Host code: it reads the teacher runs' records and checkpoints. teacher_agents gives what the
distillation compiles (each configuration's index and the teacher's agent), teacher_states the
seeds' train states it runs on, stacked on a leading seed axis as the carry's are, and
teacher_rings (with TrainConfig.distill_teacher_rings) the teacher runs' own replay rings.
"""

from __future__ import annotations

import json
import os

from mjx_racer.learn import agents, sensor_dropout
from mjx_racer.training import checkpoint, config as config_lib, run_folder


def config_index(subset: tuple, sensors: tuple) -> int:
  """Row of sensor_dropout.dropping_configs(len(sensors)) that keeps exactly `subset`."""
  mask = [s in subset for s in sensors]
  return next(j for j, row in enumerate(sensor_dropout.dropping_configs(len(sensors))) if list(row) == mask)


def teacher_agents(config: config_lib.TrainConfig) -> tuple:
  """((configuration index, teacher Agent), ...) of config.distill_config_teachers; ValueError
  for a teacher folder that is not a run or has another number of seeds than config (make_distill
  refuses a teacher that reads a sensor its configuration drops)."""
  out = []
  for text in config.distill_config_teachers:
    subset, run, _ = config_lib.parse_config_teacher(text)
    teacher, _, _ = run_folder.read_run(run)
    if teacher.seeds != config.seeds:
      raise ValueError(f"{run}: a teacher run needs the run's seed count ({config.seeds}), it has {teacher.seeds}")
    out.append((config_index(subset, config.sensors), agents.make_agent(teacher.agent, teacher.sensors)))
  return tuple(out)


def teacher_states(config: config_lib.TrainConfig) -> tuple:
  """The train states of config.distill_config_teachers (each its seeds' stacked, NumPy), in
  teacher_agents' order; ValueError for a missing or damaged checkpoint."""
  from mjx_racer.evaluation.policy import load_train_states  # evaluation builds on training

  return tuple(
    load_train_states(run, which)[1]
    for _, run, which in map(config_lib.parse_config_teacher, config.distill_config_teachers)
  )


def teacher_rings(config: config_lib.TrainConfig) -> tuple:
  """The replay rings of config.distill_config_teachers' runs (each its seeds' stacked, NumPy, from
  RUN/checkpoint.npz), in teacher_agents' order, with config.distill_teacher_rings; () without it.
  ValueError for a missing or damaged checkpoint."""
  if not config.distill_teacher_rings:
    return ()
  from mjx_racer.training import trainer as trainer_lib  # the trainer builds on the teachers

  out = []
  for _, run, _ in map(config_lib.parse_config_teacher, config.distill_config_teachers):
    teacher, track_json, _ = run_folder.read_run(run)
    trainer = trainer_lib.make_trainer(teacher, json.dumps(track_json, sort_keys=True))
    template = run_folder.carry_shapes(trainer, teacher).buffer
    ring, _ = checkpoint.load(os.path.join(run, checkpoint.FILENAME), template, prefix=".buffer")
    out.append(ring)
  return tuple(out)


def describe(config: config_lib.TrainConfig) -> dict:
  """{configuration index: its teacher, RUN[:best]} for the distillation's report."""
  out = {}
  for text in config.distill_config_teachers:
    subset, _, _ = config_lib.parse_config_teacher(text)
    out[config_index(subset, config.sensors)] = text.partition("=")[2]
  return out
