"""Learner rows of `mjx-racer bench`: replay memory, and our training loop against brax SAC (host code).

Both learners run on the same environment with flat `physical`+`laser`
observations, the same number of environments, minibatch size and gradient
updates per vectorized environment step; steps/s excludes compilation (brax: the
best `training/sps` of its epochs after the first; ours: the best of 3 windows),
and each is the best of LEARN_ROUNDS runs made in turns with the others. Each runs
on one device and, where there are two, on two: our asynchronous loop (act on one,
learn on the other; with and without simultaneous actor and critic updates, which
brax SAC makes) and brax SAC split over both. The goal row compares the fastest of each.
Our one-device training step is then split: the env step and the update, each
timed alone. The multimodal rows do the same for the all-sensor learner at
cpu-default's settings (envs, minibatch, updates per step, networks, fusion), with the actor's own
extractors and with the critic's (--shared-encoder), the ratios side by side.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
from brax.envs.base import Wrapper

from mjx_racer.sim import spec

FLAT_SENSORS = ("physical", "laser")
LEARN_ROUNDS = 2
"""Each learner is timed this many times, in turns with the others; its best is kept."""


class FlatObsWrapper(Wrapper):
  """Concatenates the dict observation into one float vector (what brax's trainers expect)."""

  def reset(self, rng):
    state = self.env.reset(rng)
    return state.replace(obs=self._flat(state.obs))

  def step(self, state, action):
    state = self.env.step(state, action)
    return state.replace(obs=self._flat(state.obs))

  @property
  def observation_size(self) -> int:
    return int(sum(math.prod(s) for s in self.env.observation_size.values()))

  @staticmethod
  def _flat(obs):
    return jnp.concatenate(
      [
        obs[k].reshape(obs[k].shape[:-2] + (-1,)) if k == "laser" else obs[k]
        for k in sorted(obs, key=FLAT_SENSORS.index)
      ],
      axis=-1,
    )


def _patch_device_put_replicated() -> None:
  """brax 0.14.2 calls jax.device_put_replicated, which jax 0.10 removed: stack and place with pmap."""
  if hasattr(jax, "device_put_replicated"):
    return

  def device_put_replicated(x, devices):
    stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
    return jax.pmap(lambda y: y, devices=devices)(stacked)

  jax.device_put_replicated = device_put_replicated


def brax_sac_rate(
  track: str, num_envs: int, batch_size: int, updates: int, steps: int, max_steps: int, devices: int = 1
) -> float:
  """Environment steps/s of brax.training.agents.sac.train on `devices` local devices (best epoch after
  the first). On D devices brax splits the envs and each minibatch over them and averages the gradients."""
  from brax.training.agents.sac import train as sac

  from mjx_racer.sim.env import make_env

  _patch_device_put_replicated()
  env = FlatObsWrapper(make_env(track, FLAT_SENSORS, max_steps=max_steps, random_start=True))
  rates = []
  sac.train(
    environment=env,
    num_timesteps=steps,
    episode_length=max_steps,
    num_envs=num_envs,
    num_eval_envs=num_envs,
    batch_size=batch_size,
    grad_updates_per_step=updates,
    num_evals=4,
    min_replay_size=batch_size * 4,
    max_replay_size=50_000,
    max_devices_per_host=devices,
    progress_fn=lambda step, m: rates.append(m["training/sps"]) if "training/sps" in m else None,
  )
  return max(rates[1:] or rates)


def step_breakdown(config, repeats: int = 5) -> dict:
  """Milliseconds of the two parts of a training step, each timed alone in a jitted scan of
  chunk_steps (best of `repeats`, one seed): 'env' = one vectorized env step with random actions,
  'update' = one agent update on a fixed minibatch sampled from the trainer's filled buffer, and
  with camera_free_updates 'camera_free_update' = one camera-free update (its batch size, no frames),
  with distill_updates 'distill_step' = one distillation step (learn.distill)."""
  from mjx_racer.bench.throughput import warm_trainer
  from mjx_racer.learn import distill, replay
  from mjx_racer.training import config as config_lib

  trainer, carry = warm_trainer(config)
  one = jax.tree_util.tree_map(lambda x: x[0], carry)  # the seed axis off
  n, length, agent = config.num_envs, config.chunk_steps, trainer.agent
  batch = replay.sample(one.buffer, jax.random.PRNGKey(1), config.batch_size, config.gamma)

  def env_steps(state, key):
    def env_step(s, k):
      actions = jax.random.uniform(k, (n, spec.ACTION_SIZE), minval=-1.0, maxval=1.0)
      return jax.vmap(trainer.env.step)(s, actions), None

    return jax.lax.scan(env_step, state, jax.random.split(key, length))[0]

  def updates(train_state, key):
    def update_step(ts, k):
      return agent.update(ts, batch, k)[0], None

    return jax.lax.scan(update_step, train_state, jax.random.split(key, length))[0]

  def free_updates(train_state, key):
    free = replay.sample(one.buffer, jax.random.PRNGKey(2), config.camera_free_batch_size, config.gamma)
    strip = lambda obs: {s: x for s, x in obs.items() if s != "camera"}
    free = dataclasses.replace(free, obs=strip(free.obs), next_obs=strip(free.next_obs))

    def update_step(ts, k):
      return agent.update_camera_free(ts, free, k)[0], None

    return jax.lax.scan(update_step, train_state, jax.random.split(key, length))[0]

  parts = [("env", env_steps, one.env_state), ("update", updates, one.train_state)]
  if config.camera_free_updates:
    parts.append(("camera_free_update", free_updates, one.train_state))
  if config.distill_updates:
    probs = config_lib.dropout_probs(config)
    steps = distill.make_distill(agent, probs, length, config.distill_batch_size, config.distill_lr)
    parts.append(("distill_step", lambda ts, key: steps(ts, one.buffer, key)[0], one.train_state))
  out = {}
  for name, fn, arg in parts:
    fn = jax.jit(fn)
    jax.block_until_ready(fn(arg, jax.random.PRNGKey(0)))
    best = math.inf
    for r in range(repeats):
      t = time.perf_counter()
      jax.block_until_ready(fn(arg, jax.random.PRNGKey(r)))
      best = min(best, time.perf_counter() - t)
    out[name] = 1e3 * best / length
  return out


def preset_config(preset: str, **extra):
  """(the preset, the `throughput` keywords of its all-sensor learner: algorithm, envs, minibatch,
  updates per step and networks, plus `extra`)."""
  from mjx_racer.training import presets

  base = presets.PRESETS[preset]
  options = dict(
    num_envs=base.num_envs,
    batch_size=base.batch_size,
    updates_per_step=base.updates_per_step,
    steps=base.num_envs * 200,
    hidden=base.agent.hidden,
    preset=preset,
    algo=base.agent.algo,
  )
  return base, {**options, **extra}


def preset_learner(args, preset: str, prefix: str):
  """(rows, (rate, parts), measure) for the all-sensor learner of a preset (its algorithm, envs,
  minibatch, updates per step, networks and fusion): env steps/s and updates/s of the one-device
  training loop, the env step, the update and (where the preset distils) one distillation step
  each timed alone, as rows named `prefix`_...; (rate, parts) are the loop's env steps/s and the
  step_breakdown behind them; `measure(**extra)` times the same with further options."""
  from mjx_racer.bench import throughput

  base, _ = preset_config(preset)
  n, batch, u = base.num_envs, base.batch_size, base.updates_per_step

  def measure(**extra):
    """(the training loop's env steps/s, step_breakdown) at the preset's settings plus `extra`."""
    options = preset_config(preset, **extra)[1]
    rate = throughput.throughput(args.track, base.sensors, **options)
    config = throughput.throughput_config(args.track, base.sensors, **options)
    return rate, step_breakdown(config, repeats=args.repeats)

  rate, parts = measure()
  what = f"{preset} ({base.agent.algo}): all sensors, {n} envs, batch {batch}, U={u}, fusion {base.agent.fusion}"
  rows = [
    (f"{prefix}_train_env_steps_per_s", rate, None, "{:,.0f}", f"{what}, one device"),
    (f"{prefix}_updates_per_s", rate / n * u, None, "{:,.0f}", "the same loop's gradient updates/s"),
    (f"{prefix}_env_step_ms", parts["env"], None, "{:.2f}", f"{n} env steps alone (all sensors)"),
    (f"{prefix}_update_ms", parts["update"], None, "{:.2f}", f"one update (batch {batch}) alone"),
  ]
  if base.distill_updates:
    d, b = base.distill_updates, base.distill_batch_size
    rows += [
      (f"{prefix}_distill_step_ms", parts["distill_step"], None, "{:.2f}", f"one distillation step (batch {b}) alone"),
      (f"{prefix}_distill_s", parts["distill_step"] * d / 1e3, None, "{:.1f}", f"the {d} distillation steps of a run"),
    ]
  return rows, (rate, parts), measure


def multimodal_rows(args, preset: str = "cpu-default"):
  """Rows for the all-sensor learner at a preset's settings (preset_learner), and what the shared
  encoder and the camera-free critic change in it."""
  from mjx_racer.bench import throughput

  rows, (rate, parts), measure = preset_learner(args, preset, "multimodal")
  shared_rate, shared_parts = measure(shared_encoder=True)
  rows += [
    (
      "multimodal_update_ms_shared_encoder",
      shared_parts["update"],
      None,
      "{:.2f}",
      "the same update with --shared-encoder (the actor reads the critic's extractors)",
    ),
    (
      "multimodal_update_speedup_shared_encoder",
      parts["update"] / shared_parts["update"],
      None,
      "{:.2f}x",
      "one update, separate extractors / --shared-encoder",
    ),
    (
      "multimodal_train_speedup_shared_encoder",
      shared_rate / rate,
      None,
      "{:.2f}x",
      "the training loop's env steps/s, --shared-encoder / separate extractors",
    ),
  ]
  base = preset_config(preset)[0]
  free_config = throughput.throughput_config(
    args.track, base.sensors, **preset_config(preset, **camera_free_options(base))[1]
  )
  free_parts = step_breakdown(free_config, repeats=args.repeats)
  c, free = free_config.camera_free_updates, free_config.camera_free_batch_size
  rows += [
    (
      "multimodal_update_ms_camera_free_critic",
      free_parts["update"],
      None,
      "{:.2f}",
      "the same update with --critic-sensors physical,laser (the critic without the camera)",
    ),
    (
      "multimodal_camera_free_update_ms",
      free_parts["camera_free_update"],
      None,
      "{:.2f}",
      f"one camera-free update (batch {free}, no frames) alone; --camera-free-updates {c} makes {c} per step",
    ),
  ]
  return rows


def camera_shift_rows(args, preset: str = "cpu-default", pad: int = 4, repeats: int = 2):
  """Rows for what `--camera-shift` costs where it is meant to be used: the preset's all-sensor
  learner with --shared-encoder and 4 updates of 128 per env step, the training loop's env steps/s
  without and with the shifts, measured in turn `repeats` times (best of each kept)."""
  from mjx_racer.bench import throughput
  from mjx_racer.training import presets

  base = presets.PRESETS[preset]
  n, batch, u = base.num_envs, 128, 4
  options = dict(hidden=base.agent.hidden, preset=preset, shared_encoder=True)
  best = {0: 0.0, pad: 0.0}
  for _ in range(repeats):
    for shift in best:
      rate = throughput.throughput(
        args.track,
        base.sensors,
        num_envs=n,
        batch_size=batch,
        updates_per_step=u,
        steps=n * 100,
        camera_shift=shift,
        **options,
      )
      best[shift] = max(best[shift], rate)
  what = f"{preset}'s learner, all sensors, --shared-encoder, {n} envs, batch {batch}, U={u}"
  return [
    ("multimodal_train_env_steps_per_s_b128u4", best[0], None, "{:,.1f}", what),
    (
      "multimodal_train_env_steps_per_s_camera_shift",
      best[pad],
      None,
      "{:,.1f}",
      f"the same with --camera-shift {pad}",
    ),
    (
      "multimodal_train_slowdown_camera_shift",
      best[0] / best[pad],
      None,
      "{:.2f}x",
      f"env steps/s without / with --camera-shift {pad}",
    ),
  ]


def camera_free_options(base) -> dict:
  """The camera-free critic and updates for the bench: the preset's own, else 4 of 128 samples."""
  if base.camera_free_updates:
    return dict(critic_sensors=base.agent.critic_sensors)
  return dict(critic_sensors=("physical", "laser"), camera_free_updates=4, camera_free_batch_size=128)


def learn_rows(args):
  """Rows (key, value, goal, format, note) for the learner part of the bench."""
  from mjx_racer.bench import throughput
  from mjx_racer.training import presets

  rows = []
  sensors, preset = spec.SENSORS, presets.PRESETS["cpu-default"]
  for key, config, note in (
    ("replay_bytes_per_transition", preset, "all sensors, cpu-default"),
    (
      "replay_bytes_per_transition_start_history",
      dataclasses.replace(preset, start_history=True),
      "the same with --start-history",
    ),
  ):
    rows.append(
      (
        key,
        throughput.replay_bytes_per_transition(sensors, config),
        lambda v: v <= 13_000,
        "{:,.0f}",
        f"{note}; goal <= 13 KB",
      )
    )
  num_envs, batch, updates, steps = 16, 64, 1, 16 * 800
  two = jax.local_device_count() >= 2
  loops = [  # (name, row key, throughput options, note); the asynchronous ones need two devices
    (
      "one-device",
      "train_env_steps_per_s",
      {},
      f"DDPG + SD, 2x256 hidden, {num_envs} envs, batch {batch}, U={updates}, one device",
    ),
    (
      "asynchronous",
      "train_env_steps_per_s_async",
      dict(asynchronous=True),
      "the same, --asynchronous: acting on one device while learning on another",
    ),
    (
      "asynchronous + simultaneous updates",
      "train_env_steps_per_s_async_simultaneous",
      dict(asynchronous=True, simultaneous_updates=True),
      "the same, also --simultaneous-updates (actor and critic gradients from one state, as brax SAC)",
    ),
  ][: 3 if two else 1]
  sac_devices = (1, 2) if two else (1,)
  ours, sac = {name: 0.0 for name, *_ in loops}, dict.fromkeys(sac_devices, 0.0)
  for _ in range(LEARN_ROUNDS):  # in turns, so that a slow spell of the machine hits both sides
    for name, _, options, _ in loops:
      ours[name] = max(
        ours[name],
        throughput.throughput(
          args.track,
          FLAT_SENSORS,
          num_envs=num_envs,
          batch_size=batch,
          updates_per_step=updates,
          steps=steps,
          hidden=256,
          **options,
        ),
      )
    for d in sac_devices:
      sac[d] = max(sac[d], brax_sac_rate(args.track, num_envs, batch, updates, steps, max_steps=1000, devices=d))
  rows += [(key, ours[name], None, "{:,.0f}", note) for name, key, _, note in loops]
  parts = step_breakdown(
    throughput.throughput_config(args.track, FLAT_SENSORS, num_envs, batch, updates, steps, hidden=256),
    repeats=args.repeats,
  )
  rows.append(
    ("train_step_ms", 1e3 * num_envs / ours["one-device"], None, "{:.2f}", f"one training step of {num_envs} envs")
  )
  rows.append(("train_env_step_ms", parts["env"], None, "{:.2f}", f"of which: {num_envs} env steps alone"))
  rows.append(("train_update_ms", parts["update"], None, "{:.2f}", f"of which: one update (batch {batch}) alone"))
  rows.append(
    ("brax_sac_env_steps_per_s", sac[1], None, "{:,.0f}", "brax defaults (2x256), same env, envs, batch, U, one device")
  )
  if two:
    rows.append(
      (
        "brax_sac_env_steps_per_s_2dev",
        sac[2],
        None,
        "{:,.0f}",
        "the same on 2 devices (envs and minibatch split, gradients averaged)",
      )
    )
  best_sac = max(sac.values())
  rows.append(
    (
      "train_speedup_vs_brax_sac_sync",
      ours["one-device"] / best_sac,
      None,
      "{:.2f}x",
      "one-device loop / brax SAC's faster row",
    )
  )
  if two:
    rows.append(
      (
        "train_speedup_vs_brax_sac_async",
        ours["asynchronous"] / best_sac,
        None,
        "{:.2f}x",
        "asynchronous loop (the default sequential updates) / brax SAC's faster row",
      )
    )
  which = max(ours, key=ours.get)
  rows.append(
    (
      "train_speedup_vs_brax_sac",
      ours[which] / best_sac,
      lambda v: v >= 1.5,
      "{:.2f}x",
      f"our fastest loop ({which}) / brax SAC's faster row; goal >= 1.5x",
    )
  )
  make_train = preset_learner(args, "cpu-naf", "make_train")[0]  # the learner of `make train`, NAF
  return rows + multimodal_rows(args) + make_train + camera_shift_rows(args)
