"""Tests for mjx_racer.cli.options and the generated flags of `mjx-racer train` (cli/train.py)."""

import argparse
import dataclasses
import json
import os

import pytest

from mjx_racer.cli import options, train as train_cli
from mjx_racer.learn.agents import AgentConfig
from mjx_racer.training import config as config_lib, presets

HAND_WRITTEN = ("config", "out", "resume", "devices", "coordinator", "num_processes", "process_id")
# `mjx-racer train`'s flags before they were generated from the config dataclasses, with their metavars
# (None = a --flag/--no-flag pair) and choices: each must stay, accepting the same values.
TODAY = {
  "--config": "CONFIG",
  "--algo": "ALGO",
  "--sensors": "SENSORS",
  "--dropout": "DROPOUT",
  "--dropout-probs": "P,P,...",
  "--aux-weight": "AUX_WEIGHT",
  "--fusion": "{paper,balanced}",
  "--sd-objective": "{sampled,all}",
  "--critic-dropout": None,
  "--lr-decay-updates": "N",
  "--n-step": "N_STEP",
  "--start-speed-max": "V",
  "--start-history": None,
  "--brake-prob": "P",
  "--brake-anneal": None,
  "--grad-clip": "G",
  "--twin-critic": None,
  "--target-noise": "SIGMA",
  "--simultaneous-updates": None,
  "--target-batch-stats": None,
  "--asynchronous": None,
  "--eval-episodes": "E",
  "--stop-when-lapped": None,
  "--eval-every": "N",
  "--track": "TRACK",
  "--steps": "STEPS",
  "--num-envs": "NUM_ENVS",
  "--batch-size": "BATCH_SIZE",
  "--updates-per-step": "UPDATES_PER_STEP",
  "--seeds": "SEEDS",
  "--seed": "SEED",
  "--out": "OUT",
  "--resume": "RUN",
  "--devices": "D",
  "--coordinator": "HOST:PORT",
  "--num-processes": "P",
  "--process-id": "I",
}
OLD_CONFIG = os.path.join(os.path.dirname(__file__), "data", "old_config.json")


def _parser():
  parser = argparse.ArgumentParser(prog="mjx-racer train")
  train_cli.add_arguments(parser)
  return parser


def test_every_config_field_has_a_flag_and_every_flag_is_a_field_or_hand_written():
  fields = [f.name for f in dataclasses.fields(config_lib.TrainConfig) if f.name != "agent"]
  fields += [f.name for f in dataclasses.fields(AgentConfig)]
  assert sorted(train_cli.OPTIONS) == sorted(fields)
  dests = [a.dest for a in _parser()._actions if a.dest != "help"]
  assert sorted(dests) == sorted(fields + list(HAND_WRITTEN))
  args = _parser().parse_args([])
  assert all(getattr(args, name) is None for name in fields)  # None = the preset's value


def test_help_lists_todays_flags_with_their_metavars():
  usage = " ".join(_parser().format_help().split())
  for flag, metavar in TODAY.items():
    wanted = f"[{flag} | --no-{flag[2:]}]" if metavar is None else f"[{flag} {metavar}]"
    assert wanted in usage, wanted


def test_flags_parse_to_the_config_they_name(tmp_path):
  args = _parser().parse_args(
    [
      "--config",
      "smoke",
      "--out",
      str(tmp_path / "run"),
      "--sensors",
      "laser,physical",
      "--dropout-probs",
      "0.2,0.3,0.5",
      "--no-critic-dropout",
      "--twin-critic",
      "--gamma",
      "0.9",
      "--n-step",
      "3",
      "--fusion",
      "balanced",
      "--eval-every",
      "800",
      "--random-start",
    ]
  )
  config = train_cli.resolve_args(args)[0]
  assert config.sensors == ("physical", "laser") and config.agent.dropout_probs == (0.2, 0.3, 0.5)
  assert config.agent.critic_dropout is False and config.agent.twin_critic is True
  assert (config.gamma, config.n_step, config.agent.fusion) == (0.9, 3, "balanced")
  assert config.eval_every == 800 and config.random_start is True
  assert config == dataclasses.replace(
    presets.SMOKE, sensors=config.sensors, eval_every=800, gamma=0.9, n_step=3, agent=config.agent
  )
  with pytest.raises(SystemExit):
    _parser().parse_args(["--fusion", "mean"])
  with pytest.raises(ValueError, match="gamma"):
    train_cli.resolve_args(_parser().parse_args(["--config", "smoke", "--out", str(tmp_path), "--gamma", "2"]))


def test_help_is_the_first_sentence_of_the_field_docstring():
  docs = options.field_docs(AgentConfig)
  assert docs["tau"] == "Polyak rate of the target networks (DDPG paper value)."
  assert options.first_sentence(docs["twin_critic"]).endswith("(TD3, Fujimoto et al. 2018).")
  helps = {a.dest: a.help for a in _parser()._actions}
  assert helps["warmup_steps"] == "Env steps (summed over envs) of uniformly random actions before learning starts."
  with pytest.raises(ValueError, match="agent"):
    options.add_field_options(argparse.ArgumentParser(), config_lib.TrainConfig, ["agent"])


def test_a_config_json_written_by_465820a_still_loads_with_its_hash():
  with open(OLD_CONFIG) as f:
    record = json.load(f)
  config, track_json = config_lib.from_record(record)
  expected = presets.resolve(
    "cpu-default",
    track="tiny",
    sensors="physical,laser",
    steps=8000,
    eval_every=4000,
    distill_updates=0,
    distill_teacher="last",
    stop_patience=0,
    keep_best=False,
  )  # the preset distils, stops on patience and keeps the best since; a record without the fields means none
  assert config == expected and (config.batch_size, config.gamma, config.n_step) == (16, 0.97, 3)
  assert track_json["name"] == "tiny" and record["preset"] == "cpu-default"
  assert config_lib.config_hash(config, track_json) == "fab13d4c937f85be"  # its hash at 465820a: it resumes
