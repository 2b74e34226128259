"""Bench helpers that are not timings: the flat-observation adapter for brax's trainers, the table."""

import dataclasses

import jax
import numpy as np
import pytest

from mjx_racer import make_env
from mjx_racer.bench.suite import markdown_table
from mjx_racer.bench.learn import FlatObsWrapper


def test_flat_obs_wrapper_concatenates_physical_then_laser():
  env = make_env("tiny", ("physical", "laser"))
  flat = FlatObsWrapper(env)
  assert flat.observation_size == 10 + 4 * 19
  key = jax.random.PRNGKey(0)
  state, ref = jax.jit(flat.reset)(key), jax.jit(env.reset)(key)
  np.testing.assert_array_equal(state.obs[:10], ref.obs["physical"])
  np.testing.assert_array_equal(state.obs[10:].reshape(4, 19), ref.obs["laser"])


def test_markdown_table_marks_goals():
  rows = [("a", "1", "yes", "goal"), ("b", "2", "NO", "goal"), ("c", "3", "", "info")]
  md = markdown_table(rows, {"num_envs": 64, "track": "tiny", "n_devices": 2, "device": "cpu"})
  assert "| b | 2 | NO | goal |" in md and "| c | 3 | - | info |" in md


def test_bad_bench_options_fail_before_measuring(capsys):
  from mjx_racer.cli import main

  for argv in (["--skip", "camera"], ["--sweep", "64,x"], ["--sweep", "0"], ["--num-envs", "0"]):
    assert main(["bench", *argv]) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mjx-racer: error:"), err


@pytest.mark.slow
def test_step_breakdown_times_env_and_update_alone():
  from mjx_racer.bench import throughput
  from mjx_racer.bench.learn import step_breakdown

  config = throughput.throughput_config(
    "tiny", ("physical",), num_envs=2, batch_size=8, updates_per_step=1, steps=0, hidden=16
  )
  assert config.warmup_steps == 2 and config.agent.aux_weight == 0 and config.agent.dropout == "sensor"
  parts = step_breakdown(config, repeats=1)  # physical only: the cheapest trainer to compile
  assert set(parts) == {"env", "update"} and all(0 < v < 1e3 for v in parts.values())
  with_distill = step_breakdown(dataclasses.replace(config, distill_updates=10, distill_batch_size=8), repeats=1)
  assert set(with_distill) == {"env", "update", "distill_step"} and with_distill["distill_step"] > 0


def test_preset_learner_times_the_presets_own_algorithm_and_names_its_rows(monkeypatch):
  """`make train`'s learner is NAF: its rows must time cpu-naf's NAF, not the bench's DDPG default."""
  import argparse

  from mjx_racer.bench import learn, throughput

  seen = []
  monkeypatch.setattr(throughput, "throughput", lambda *a, **k: seen.append(k["algo"]) or 1600.0)
  monkeypatch.setattr(
    learn, "step_breakdown", lambda config, repeats: {"env": 2.0, "update": 7.0, "distill_step": 27.0}
  )
  args = argparse.Namespace(track="training", repeats=1)
  rows, _, _ = learn.preset_learner(args, "cpu-naf", "make_train")
  values = {name: value for name, value, *_ in rows}
  assert seen == ["naf"]
  assert values == {
    "make_train_train_env_steps_per_s": 1600.0,
    "make_train_updates_per_s": 100.0,  # 16 envs, one update per vectorized step
    "make_train_env_step_ms": 2.0,
    "make_train_update_ms": 7.0,
    "make_train_distill_step_ms": 27.0,
    "make_train_distill_s": 54.0,  # 2,000 steps
  }
  assert "cpu-naf (naf)" in rows[0][-1]
  learn.preset_learner(args, "cpu-default", "multimodal")
  assert seen == ["naf", "ddpg"]
