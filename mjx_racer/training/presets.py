"""The named training presets and `resolve`: a preset's TrainConfig with overrides, validated.

    config = resolve("cpu-default", steps=50_000, algo="naf")   # preset, then overrides

Resolution order: the preset's TrainConfig, then overrides through `dataclasses.replace`
(agent fields such as `algo`, `dropout`, `aux_weight` go into the nested AgentConfig), then the
settings that follow from the result where the overrides do not set them: the laser-only learner
(LASER_ONLY, per preset), and no distillation, patience, best-policy teacher or kept best where
they cannot apply.
"""

from __future__ import annotations

import dataclasses

from mjx_racer.learn.agents import AgentConfig
from mjx_racer.sim import spec
from mjx_racer.training.config import AGENT_FIELDS, TRAIN_FIELDS, TrainConfig, distill_applies

SMOKE = TrainConfig(
  track="tiny",
  sensors=("physical", "laser"),
  max_steps=300,
  eval_max_steps=400,
  agent=AgentConfig(
    algo="ddpg", dropout="sensor", hidden=64, reward_scale=0.1, tau=0.01, actor_lr=1e-3, critic_lr=1e-3
  ),
  num_envs=8,
  steps=24_000,
  updates_per_step=2,
  batch_size=64,
  buffer_capacity=16_000,
  warmup_steps=2_000,
  chunk_steps=100,
  log_every=4_000,
  eval_every=12_000,
  checkpoint_every=12_000,
  noise_start=0.6,
  noise_end=0.1,
  noise_decay_steps=16_000,
  ou_mean_accel=0.3,
)
"""Tiny track, physical + laser, small networks: a fast end-to-end check."""

CPU_DEFAULT = TrainConfig(
  track="training",
  sensors=("physical", "laser", "camera"),
  max_steps=1000,
  eval_max_steps=2500,
  start_speed_max=20.0,
  agent=AgentConfig(
    algo="ddpg",
    dropout="sensor",
    hidden=200,
    reward_scale=0.1,
    tau=0.01,
    actor_lr=3e-4,
    critic_lr=1e-3,
    preact_reg=1e-2,
    target_batch_stats=True,
  ),
  num_envs=16,
  steps=160_000,
  updates_per_step=1,
  batch_size=16,
  gamma=0.97,
  n_step=3,
  buffer_capacity=65_536,
  warmup_steps=4_000,
  chunk_steps=100,
  log_every=8_000,
  eval_every=16_000,
  eval_episodes=8,
  checkpoint_every=32_000,
  noise_start=0.6,
  noise_end=0.05,
  noise_decay_steps=160_000,
  ou_mean_accel=0.0,
  brake_prob=0.1,
  brake_anneal=True,
  stop_when_lapped=True,
  stop_patience=2,
  distill_updates=2000,
  distill_teacher="best",
  keep_best=True,
)
"""DDPG + Sensor Dropout, all three sensors, the training circuit, sized for a 2-core CPU.

- Networks: the paper's fusion; Sensor Dropout masks the actor only, the critic sees every
  sensor. (`fusion="balanced"` and `start_history=True` are options; see docs/sensor-dropout.md.)
- Exploring starts: training episodes start at a random centerline point and a random speed in
  [0, 20] m/s; 10% of steps brake by a uniform amount, a fraction that decays with the noise
  scale (brake_anneal) to 0.8%.
- Learning: minibatch 16 after each step of the 16 envs, 3-step returns, gamma 0.97,
  tau 0.01, a pre-tanh penalty of 1e-2 with unbiased noise (the throttle stays off its bound),
  and Bellman targets that normalise next states with their own batch statistics.
- Evaluation: 8 deterministic episodes (the track's start and 7 random starts, speed 0) every
  16k env steps; best.npz keeps the one with the most laps; the run stops at the first
  evaluation in which every episode of every seed laps (stop_when_lapped), or once every seed's
  best has lapped and two evaluations have not beaten it (stop_patience).
- Distillation: at the end, each seed's best-evaluated all-sensor policy (best.npz) teaches every
  sub-policy its actions in 2,000 steps of 128 replay states, and the last checkpoint holds the
  result (distill_updates, distill_teacher; off where config.distill_applies does not hold). Where
  it does not, the last checkpoint holds each seed's best-evaluated train state (keep_best)."""

CPU_NAF = dataclasses.replace(
  CPU_DEFAULT,
  agent=dataclasses.replace(CPU_DEFAULT.agent, algo="naf", preact_reg=1e-3),
  ou_mean_accel=0.3,
  stop_patience=0,
  distill_batch_size=64,
)
"""NAF + Sensor Dropout, otherwise cpu-default; what `make train` runs, because its distilled
sub-policies without the camera drive from more starts than cpu-default's. NAF's mu learns only
through the advantage term, so it gets a weaker pre-tanh penalty (1e-3) and throttle-biased noise
(OU mean 0.3 on the accelerator). It does not stop on patience: its evaluations can fall for many
evaluations and then rise above their best (docs/sensor-dropout.md). Its distillation draws 64
replay states per step instead of 128: as many held-out starts lap, and the distillation takes
60-75% of the time."""

PAPER = TrainConfig(
  track="training",
  sensors=("physical", "laser", "camera"),
  max_steps=2000,
  eval_max_steps=4000,
  agent=AgentConfig(algo="ddpg", dropout="sensor", hidden=200, actor_lr=1e-4, critic_lr=1e-3, tau=1e-3),
  num_envs=1,
  steps=2_000_000,
  updates_per_step=1,
  batch_size=16,
  gamma=0.99,
  buffer_capacity=100_000,
  warmup_steps=1_000,
  chunk_steps=1_000,
  log_every=10_000,
  eval_every=100_000,
  checkpoint_every=100_000,
  noise_start=1.0,
  noise_end=0.1,
  noise_decay_steps=1_000_000,
)
"""Supplementary B hyper-parameters: minibatch 16, Adam 1e-4 / 1e-3, one env, OU noise."""

PRESETS = {"smoke": SMOKE, "cpu-default": CPU_DEFAULT, "cpu-naf": CPU_NAF, "paper": PAPER}

LASER_ONLY = {
  "cpu-default": dict(batch_size=128, updates_per_step=4, gamma=0.995, stop_patience=0),
  "cpu-naf": dict(batch_size=128, updates_per_step=4),
}
"""The learner of these presets for a run of the laser alone: 4 updates of 128 per vectorized step of
16 envs, 32 minibatch samples per transition collected instead of 1. Without the camera an update
costs little, and with these samples the laser policies' last checkpoints lap from many more
held-out starts. Measured as no better elsewhere, so not applied there: NAF's physical+laser Sensor
Dropout runs lapped from fewer starts, and DDPG's physical ones no more. DDPG's laser policy also
discounts by 0.995 instead of 0.97: at 0.97 it drives into the corners too fast and leaves the
track, with the longer horizon it leaves the track less often and laps from more held-out
starts; NAF's laps from fewer at 0.99. And it does not stop on patience (as cpu-naf does not):
its evaluations can fall for two evaluations and then rise above their best, and the seeds that
stopped there lapped from fewer held-out starts (docs/presets.md, "The laser alone")."""


def resolve(preset: str = "cpu-default", **overrides) -> TrainConfig:
  """The preset's config with overrides applied (None values are skipped), validated.

  Args:
    preset: a name in PRESETS.
    **overrides: TrainConfig fields (steps, batch_size, gamma, ...) or AgentConfig fields (algo, dropout,
      aux_weight, ...), which go into the nested AgentConfig.
  Returns:
    A validated TrainConfig.
  """
  if preset not in PRESETS:
    raise ValueError(f"config must be one of {', '.join(PRESETS)}, got {preset!r}")
  overrides = {k: v for k, v in overrides.items() if v is not None}
  unknown = sorted(set(overrides) - TRAIN_FIELDS - AGENT_FIELDS)
  if unknown:
    raise ValueError(f"unknown config field {unknown[0]!r}")
  agent_over = {k: v for k, v in overrides.items() if k in AGENT_FIELDS and k not in TRAIN_FIELDS}
  train_over = {k: v for k, v in overrides.items() if k in TRAIN_FIELDS}
  config = PRESETS[preset]
  agent = dataclasses.replace(train_over.pop("agent", config.agent), **agent_over)
  if "sensors" in train_over:
    train_over["sensors"] = _sensor_tuple(train_over["sensors"])
  config = dataclasses.replace(config, agent=agent, **train_over)
  if preset in LASER_ONLY and config.sensors == ("laser",):
    config = dataclasses.replace(config, **{k: v for k, v in LASER_ONLY[preset].items() if k not in train_over})
  if "distill_updates" not in train_over and not distill_applies(config):  # a preset's, where it cannot apply
    config = dataclasses.replace(config, distill_updates=0)
  if "stop_patience" not in train_over and (config.eval_every == 0 or not config.stop_when_lapped):
    config = dataclasses.replace(config, stop_patience=0)  # asked to train its whole budget, or no evaluations
  if "distill_teacher" not in train_over and config.eval_every == 0:  # no evaluation picks a best policy
    config = dataclasses.replace(config, distill_teacher="last")
  if "keep_best" not in train_over and (config.eval_every == 0 or config.asynchronous):
    config = dataclasses.replace(config, keep_best=False)
  return config.validate()


def _sensor_tuple(sensors) -> tuple:
  if isinstance(sensors, str):
    sensors = [s.strip() for s in sensors.split(",") if s.strip()]
  try:
    return spec.canonical_sensors(sensors)
  except ValueError as e:
    raise ValueError(f"sensors: {e}") from None
