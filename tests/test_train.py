"""Tests for mjx_racer.training (loop, config, run folder, acting, evaluator) and `mjx-racer train`."""

import csv
import dataclasses
import json
import os
import signal
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.cli import train as train_cli
from mjx_racer.evaluation import rollout
from mjx_racer.evaluation.policy import load_policy
from mjx_racer.training import acting, checkpoint, config as config_lib, evaluator, loop, presets, run_folder
from mjx_racer.training import trainer as trainer_lib
from mjx_racer.training.carry import seed_keys
from mjx_racer.sim.track import load_track

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch.BACKEND_COMPILE_EVENT

TIMING = ("wall_time_s", "steps_per_s")
TRACK = load_track("tiny").to_json()
# The smoke preset's device-side settings with a short run: every test below shares ONE compile.
SHORT = dataclasses.replace(presets.SMOKE, steps=3_200, log_every=800, eval_every=1_600, checkpoint_every=1_600)


def _rows(run_dir):
  with open(os.path.join(run_dir, "metrics.csv")) as f:
    return list(csv.DictReader(f))


def _strip(rows):
  return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _train(tmp_path, name, config=SHORT, **kw):
  run_dir = str(tmp_path / name)
  os.makedirs(run_dir, exist_ok=True)
  return run_dir, loop.run(config, TRACK, run_dir, **kw)


def _random_eval_returns(config, seeds=3):
  """Returns of the evaluation episode driven by uniform random actions (step t's from fold_in(key, t)),
  one per seed; the key is an argument, so the episode compiles once for all seeds."""
  trainer = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  env = trainer.eval_env
  act = lambda key, state: jax.random.uniform(
    jax.random.fold_in(key, state.pipeline_state.steps), (2,), minval=-1.0, maxval=1.0
  )
  episode = rollout.make_rollout(env, act)
  final = jax.jit(
    lambda key: (
      rollout.run(episode.step, key, episode.start(env.reset(jax.random.PRNGKey(0))), config.eval_max_steps)[0].ret
    )
  )
  return [float(final(jax.random.PRNGKey(seed))) for seed in range(seeds)]


LEARN = dataclasses.replace(presets.SMOKE, steps=12_000, log_every=800, eval_every=800, checkpoint_every=12_000)
"""The smoke preset's first half (its device-side settings: SHORT's compile), evaluated after every
chunk. Measured on seeds 0-3, against at most 121 for random actions: the evaluation episode scores
at most 400 up to 4.8k env steps; by 12k each seed's best is 613-2124, and 6 to 10 of its 15
evaluations beat random by 100 (seed 3 the latest, from 8k). One episode swings by 1000 between
evaluations (seed 1: 1291 at 8k, 29 at 9.6k), so the check takes the best, the one best.npz keeps."""


@pytest.mark.slow
def test_smoke_preset_learns_better_than_random(tmp_path):
  run_dir, status = _train(tmp_path, "smoke", LEARN)
  assert status == 0
  rows = _rows(run_dir)
  assert int(rows[-1]["env_steps"]) == LEARN.steps
  losses = [float(r[k]) for r in rows[2:] for k in ("critic_loss", "actor_loss", "q_mean")]  # updates from 2k
  assert np.all(np.isfinite(losses))
  norms = [float(r[k]) for r in rows[2:] for k in ("critic_grad_norm", "actor_grad_norm")]
  assert np.all(np.isfinite(norms)) and min(norms) > 0, norms
  evals = [float(r["eval_return"]) for r in rows]
  assert len(evals) == 15
  random = max(_random_eval_returns(LEARN))
  assert evals[0] < random + 100.0 < max(evals), (evals, random)  # the untrained policy does not drive


@pytest.mark.slow
def test_same_seed_same_metrics_other_seed_differs(tmp_path):
  a, _ = _train(tmp_path, "a")
  b, _ = _train(tmp_path, "b")
  c, _ = _train(tmp_path, "c", dataclasses.replace(SHORT, seed=1))
  assert len(_rows(a)) == 4
  assert _strip(_rows(a)) == _strip(_rows(b))
  assert _strip(_rows(a)) != _strip(_rows(c))
  assert _rows(a)[-1]["eval_return"] != ""


def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path):
  full, _ = _train(tmp_path, "full")

  def interrupt(chunks_done):
    if chunks_done == 1:  # after the first chunk: between checkpoints, mid-way in the run
      signal.raise_signal(signal.SIGINT)

  part, status = _train(tmp_path, "part", on_chunk=interrupt)
  assert status == loop.INTERRUPTED
  assert len(_rows(part)) == 1
  open(os.path.join(part, ".checkpoint-leftover.tmp"), "wb").write(b"half a checkpoint")
  _, status = _train(tmp_path, "part", resume=True)
  assert status == 0
  assert _strip(_rows(part)) == _strip(_rows(full))


def test_best_checkpoint_is_the_best_evaluation_and_reproduces_it(tmp_path, capsys):
  run_dir, _ = _train(tmp_path, "best", record=config_lib.run_record(SHORT, TRACK, "smoke"))
  evals = [(float(r["eval_return"]), int(r["env_steps"])) for r in _rows(run_dir) if r["eval_return"] != ""]
  assert len(evals) == 2
  best = load_policy(run_dir, which="best")
  assert (best.evaluation["eval_return"], best.evaluation["env_steps"]) == pytest.approx(max(evals))
  said = capsys.readouterr().err.strip().splitlines()[-1]  # the run's last line names its best evaluation
  assert said.startswith("best evaluation of seed 0:") and f"score {max(evals)[0]:,.0f} at {max(evals)[1]:,}" in said
  trainer = trainer_lib.make_trainer(SHORT, json.dumps(TRACK, sort_keys=True))
  stacked = jax.tree_util.tree_map(lambda x: x[None], best.train_state)  # on the loop's shardings: no recompile
  again = jax.device_get(trainer.evaluate(jax.device_put(stacked, trainer.layout.shardings().train_state)))
  np.testing.assert_allclose(again["eval_return"][0], best.evaluation["eval_return"], rtol=1e-5)
  with pytest.raises(ValueError, match="which"):
    load_policy(run_dir, which="first")
  never = dataclasses.replace(SHORT, eval_every=0)  # and no record: loop.run writes config.json itself
  with pytest.raises(ValueError, match="best checkpoint"):
    load_policy(_train(tmp_path, "never", never)[0], which="best")
  assert run_folder.read_run(str(tmp_path / "never"))[:2] == (never, TRACK)


@pytest.mark.slow
def test_stop_when_lapped_ends_the_run_at_the_first_evaluation_where_every_episode_lapped(
  tmp_path, monkeypatch, capsys
):
  """The real loop and trainer; only the evaluation's eval_lapped is set (the tiny track's short runs
  never lap): from the second evaluation on it reports every episode lapped, so the run stops there."""
  config = dataclasses.replace(SHORT, steps=4_800, stop_when_lapped=True)
  real = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  calls = []

  def evaluate(state):
    result = dict(real.evaluate(state))
    calls.append(float(result["eval_lapped"][0]))  # the real fraction (this policy: no episode laps)
    result["eval_lapped"] = jnp.full_like(result["eval_lapped"], 1.0 if len(calls) >= 2 else 0.0)
    return result

  monkeypatch.setattr(trainer_lib, "make_trainer", lambda *a, **k: dataclasses.replace(real, evaluate=evaluate))
  run_dir, status = _train(tmp_path, "stop", config)
  assert status == 0 and calls == [0.0, 0.0]  # stopped at the second of three evaluations
  rows = _rows(run_dir)
  assert int(rows[-1]["env_steps"]) == 3_200 and rows[-1]["eval_return"] != ""
  assert "stopping at 3,200 env steps" in capsys.readouterr().err
  assert checkpoint.read_manifest(os.path.join(run_dir, "checkpoint.npz"))["meta"]["env_steps"] == 3_200


@pytest.mark.slow
def test_stop_patience_ends_the_run_when_no_evaluation_beats_the_best_and_distils_it(tmp_path, monkeypatch, capsys):
  """The real loop and trainer; the evaluations (set) lap and their returns fall from the first on,
  so with a patience of 2 the run stops at the third of four evaluations and distils the first's
  policy."""
  config = dataclasses.replace(
    SHORT, steps=6_400, stop_patience=2, distill_updates=5, distill_batch_size=16, distill_teacher="best"
  )
  real = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  calls = []

  def evaluate(state):
    result = dict(real.evaluate(state))
    calls.append(len(calls))
    result["eval_return"] = jnp.full_like(result["eval_return"], 100.0 - len(calls))
    result["eval_laps"] = jnp.full_like(result["eval_return"], 0.5)  # some episodes lapped
    result["eval_lapped"] = jnp.zeros_like(result["eval_lapped"])
    return result

  monkeypatch.setattr(trainer_lib, "make_trainer", lambda *a, **k: dataclasses.replace(real, evaluate=evaluate))
  run_dir, status = _train(tmp_path, "patience", config)
  err = capsys.readouterr().err
  assert status == 0 and len(calls) == 3
  assert "stopping at 4,800 env steps" in err and "stop_patience" in err and "distilling the best" in err
  assert checkpoint.read_manifest(os.path.join(run_dir, "checkpoint.npz"))["meta"]["env_steps"] == 4_800
  best = checkpoint.read_manifest(os.path.join(run_dir, "best.npz"))["meta"]["best"][0]
  assert best["env_steps"] == 1_600
  taught, teacher = load_policy(run_dir).train_state, load_policy(run_dir, which="best").train_state
  leaves = lambda tree: jax.tree_util.tree_leaves(tree)
  assert all(np.array_equal(a, b) for a, b in zip(leaves(taught.params["critic"]), leaves(teacher.params["critic"])))


def test_compile_ahead_leaves_the_evaluation_and_the_distillation_compiled():
  """The loop's first evaluation and its distillation reuse what the background thread compiled."""
  config = dataclasses.replace(SHORT, eval_episodes=2, distill_updates=3, distill_batch_size=8)  # its own compile
  trainer = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  carry = trainer.init(np.asarray(seed_keys(config)))
  trainer_lib.compile_ahead(trainer, config, carry).join()
  trainer_lib.compile_ahead(trainer, dataclasses.replace(config, eval_every=0), carry).join()  # distils only
  plain = trainer_lib.make_trainer(SHORT, json.dumps(TRACK, sort_keys=True))
  assert trainer_lib.compile_ahead(plain, dataclasses.replace(SHORT, eval_every=0), carry) is None  # nothing to do
  compiled = []

  test_thread = threading.current_thread()

  def listener(event, seconds, **kw):  # this thread's compilations only (another test's thread may be compiling)
    if event == BACKEND_COMPILE and threading.current_thread() is test_thread:
      compiled.append(kw.get("fun_name"))

  jax.monitoring.register_event_duration_secs_listener(listener)
  try:
    jax.block_until_ready(trainer.evaluate(carry.train_state))
    jax.block_until_ready(trainer.distill(carry, (), ()))
  finally:
    jax.monitoring.unregister_event_duration_listener(listener)
  assert compiled == []


def test_keep_best_ends_the_run_with_the_best_evaluated_train_state(tmp_path, monkeypatch, capsys):
  """With the first evaluation ranked best, keep_best's last checkpoint holds it; without, the last state."""
  monkeypatch.setattr(run_folder, "eval_rank", lambda result: 0.0 if "env_steps" in result else -1.0)
  params = lambda run_dir, which: load_policy(run_dir, which=which).train_state.params
  kept, status = _train(tmp_path, "kept", dataclasses.replace(SHORT, keep_best=True))
  assert status == 0 and "holds each seed's best evaluated train state" in capsys.readouterr().err
  assert load_policy(kept, which="best").evaluation["env_steps"] == 1600
  plain, _ = _train(tmp_path, "plain")
  same = lambda a, b: all(
    np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
  )
  assert same(params(kept, "last"), params(kept, "best"))
  assert not same(params(plain, "last"), params(plain, "best")) and same(params(plain, "best"), params(kept, "best"))
  assert presets.resolve("cpu-default").keep_best and presets.resolve("cpu-naf", sensors="laser").keep_best
  assert not presets.resolve("cpu-default", eval_every=0, stop_when_lapped=False).keep_best  # nothing to keep
  with pytest.raises(ValueError, match="keep_best"):
    dataclasses.replace(SHORT, keep_best=True, eval_every=0).validate()


def test_evaluations_since_best_counts_from_the_youngest_seed(tmp_path):
  meta = dict(config_hash="h", sensors=["physical"], algo="ddpg")
  keeper = run_folder.BestKeeper(str(tmp_path), meta, 2, resume=False)
  assert keeper.evaluations_since_best(100, 100) == 0  # nothing evaluated yet
  result = lambda a, b, laps: {"eval_return": np.array([a, b]), "eval_laps": np.array(laps)}
  keeper.add(result(5.0, 1.0, [1.0, 0.0]), {"w": np.zeros((2, 1))}, 100)
  assert keeper.evaluations_since_best(400, 100) == 0  # seed 1 has not lapped yet
  keeper.add(result(4.0, 3.0, [1.0, 0.5]), {"w": np.ones((2, 1))}, 200)  # seed 1 laps at 200
  assert keeper.evaluations_since_best(400, 100) == 2


def test_best_keeper_merges_seeds_and_survives_resume(tmp_path):
  meta = dict(config_hash="h", sensors=["physical"], algo="ddpg")
  state = lambda a, b: {"w": np.array([[a, a], [b, b]], np.float32)}  # two seeds
  result = lambda a, b: {"eval_return": np.array([a, b]), "eval_laps": np.zeros(2)}
  keeper = run_folder.BestKeeper(str(tmp_path), meta, 2, resume=False)
  keeper.add(result(5.0, 1.0), state(10, 20), 100)
  keeper.add(result(4.0, 3.0), state(11, 21), 200)  # only seed 1 improves
  path = os.path.join(tmp_path, "best.npz")
  tree, saved = checkpoint.load(path, state(0, 0))
  np.testing.assert_array_equal(tree["w"][:, 0], [10, 21])
  assert [b["env_steps"] for b in saved["best"]] == [100, 200]
  resumed = run_folder.BestKeeper(str(tmp_path), meta, 2, resume=True)
  resumed.add(result(6.0, 2.0), state(12, 22), 300)  # seed 0 improves; seed 1's best comes from the file
  tree, saved = checkpoint.load(path, state(0, 0))
  np.testing.assert_array_equal(tree["w"][:, 0], [12, 21])
  assert [b["eval_return"] for b in saved["best"]] == [6.0, 3.0]


def test_best_keeper_ranks_laps_before_return(tmp_path):
  meta = dict(config_hash="h", sensors=["physical"], algo="ddpg")
  keeper = run_folder.BestKeeper(str(tmp_path), meta, 1, resume=False)
  add = lambda ret, laps, w, steps: keeper.add(
    {"eval_return": np.array([ret]), "eval_laps": np.array([laps])}, {"w": np.array([[w]], np.float32)}, steps
  )
  add(9_000.0, 0.0, 1, 100)
  add(8_000.0, 1.0, 2, 200)  # a lap with a lower return wins
  add(9_500.0, 0.0, 3, 300)  # a higher return without a lap does not
  add(8_500.0, 1.0, 4, 400)  # the same laps and a higher return does
  tree, saved = checkpoint.load(os.path.join(tmp_path, "best.npz"), {"w": np.zeros((1, 1), np.float32)})
  assert float(tree["w"][0, 0]) == 4 and saved["best"][0]["env_steps"] == 400


def test_resume_refuses_a_checkpoint_of_another_sensor_set(tmp_path):
  run_dir, _ = _train(tmp_path, "run")
  other = dataclasses.replace(SHORT, sensors=("physical",))
  with pytest.raises(ValueError, match="sensor|architecture|configuration"):
    loop.run(other, TRACK, run_dir, resume=True)


def test_seeds_get_different_keys_params_and_masks():
  config = dataclasses.replace(SHORT, seeds=2)
  keys = seed_keys(config)
  assert not np.array_equal(keys[0], keys[1])
  trainer = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  carry = trainer.init(keys)
  w = jax.tree_util.tree_leaves(carry.train_state.params)[0]
  assert w.shape[0] == 2 and not np.allclose(w[0], w[1])
  assert not np.array_equal(carry.key[0], carry.key[1])


def test_brake_exploration_replaces_the_accelerator_at_its_rate():
  config = dataclasses.replace(SHORT, num_envs=4000, brake_prob=0.25)
  draws = acting.make_draws(config, jnp.zeros((4000, 2)), 1000, jax.random.PRNGKey(3))
  brake = np.asarray(draws.brake)
  assert abs(brake.mean() - 0.25) < 0.03, brake.mean()
  policy = jnp.full((4000, 2), 0.9)
  action = np.asarray(acting.exploration_action(policy, draws, jnp.asarray(True)))
  np.testing.assert_array_equal(action[brake, 1], np.asarray(draws.brake_level)[brake])
  assert action[brake, 1].max() <= 0.0 and action[brake, 1].min() >= -1.0 and action[brake, 1].std() > 0.2
  np.testing.assert_allclose(action[~brake], np.clip(0.9 + np.asarray(draws.noise)[~brake], -1, 1))
  warmup = np.asarray(acting.exploration_action(policy, draws, jnp.asarray(False)))
  np.testing.assert_array_equal(warmup, np.asarray(draws.uniform))  # warm-up ignores brakes and policy
  off = acting.make_draws(SHORT, jnp.zeros((SHORT.num_envs, 2)), 1000, jax.random.PRNGKey(3))
  assert not np.asarray(off.brake).any()  # brake_prob 0 (the default) never brakes


def test_brake_anneal_scales_the_brake_rate_with_the_noise_scale():
  config = dataclasses.replace(
    SHORT,
    num_envs=8000,
    brake_prob=0.4,
    brake_anneal=True,
    noise_start=0.8,
    noise_end=0.0,
    noise_decay_steps=8000 * 100,
  )
  zeros = jnp.zeros((8000, 2))
  for t, rate in ((0, 0.4), (50, 0.2), (100, 0.0), (150, 0.0)):  # scale 0.8, 0.4, 0, 0 (after the decay)
    brake = np.asarray(acting.make_draws(config, zeros, t, jax.random.PRNGKey(t)).brake)
    assert abs(brake.mean() - rate) < 0.02, (t, brake.mean())
  constant = dataclasses.replace(config, brake_anneal=False)
  assert abs(np.asarray(acting.make_draws(constant, zeros, 100, jax.random.PRNGKey(1)).brake).mean() - 0.4) < 0.02


@pytest.mark.parametrize(
  "field, value",
  [
    ("brake_anneal", True),
    ("eval_episodes", 8),
    ("lr_decay_updates", 500),
    ("simultaneous_updates", True),
    ("stop_when_lapped", True),
    ("keep_best", True),
  ],
)
def test_later_fields_are_recorded_only_when_set(field, value):
  where = (lambda d: d["agent"]) if field in config_lib.AGENT_FIELDS else (lambda d: d)
  record = config_lib.to_dict(presets.SMOKE)
  assert field not in where(record)  # so runs recorded before the field keep their config hash
  assert config_lib.from_dict(record) == presets.SMOKE
  on = presets.resolve("smoke", **{field: value})
  assert where(config_lib.to_dict(on))[field] == value and config_lib.from_dict(config_lib.to_dict(on)) == on
  assert config_lib.config_hash(on, TRACK) != config_lib.config_hash(presets.SMOKE, TRACK)


def test_loop_fields_are_recorded_in_agent_where_earlier_runs_hold_them():
  config = presets.resolve("smoke", batch_size=32, gamma=0.9, n_step=2)
  record = json.loads(json.dumps(config_lib.to_dict(config)))
  assert {k: record["agent"][k] for k in config_lib.RECORDED_IN_AGENT} == dict(batch_size=32, gamma=0.9, n_step=2)
  assert not set(config_lib.RECORDED_IN_AGENT) & set(record)
  assert config_lib.from_dict(record) == config
  assert config_lib.config_hash(config, TRACK) != config_lib.config_hash(presets.SMOKE, TRACK)


@pytest.mark.slow
def test_eval_episodes_start_fixed_then_random_and_their_means_are_the_metrics():
  from mjx_racer.sim.env import make_env

  config = dataclasses.replace(SHORT, eval_episodes=3)
  trainer = trainer_lib.make_trainer(SHORT, json.dumps(TRACK, sort_keys=True))  # the module's compiled init
  random_env = make_env(load_track(TRACK), config.sensors, **config_lib.eval_env_options(config, random_start=True))
  evaluate = evaluator.make_evaluate(config, trainer.agent, trainer.eval_env, random_env)
  starts = jax.jit(evaluate.starts)()
  xy, speed = np.asarray(starts.pipeline_state.data.qpos[:, :2]), np.asarray(starts.pipeline_state.data.qvel[:, :2])
  fixed = np.asarray(jax.jit(trainer.eval_env.reset)(jax.random.PRNGKey(0)).pipeline_state.data.qpos[:2])
  np.testing.assert_array_equal(xy[0], fixed)
  assert np.linalg.norm(xy[1] - xy[0]) > 1.0 and np.linalg.norm(xy[2] - xy[1]) > 1.0 and np.all(speed == 0)
  train_state = jax.tree_util.tree_map(lambda x: x[0], trainer.init(np.asarray(seed_keys(SHORT))).train_state)
  # one program: the episodes and the summary evaluate reports
  per_episode, summary = jax.device_get(jax.jit(lambda ts: (evaluate.episodes(ts), evaluate(ts)))(train_state))
  assert per_episode["eval_progress"].shape == (3,)
  assert np.ptp(per_episode["eval_return"]) > 0  # the episodes differ, so the mean is not any one of them
  for name in ("eval_return", "eval_laps", "eval_progress", "eval_steps"):
    np.testing.assert_allclose(summary[name], np.mean(per_episode[name]), rtol=1e-5, err_msg=name)
  assert summary["eval_lapped"] == np.mean(per_episode["eval_lap_time"] > 0)  # what stop_when_lapped reads
  with pytest.raises(ValueError, match="random_env"):
    evaluator.make_evaluate(config, trainer.agent, trainer.eval_env)


def test_episode_means_average_lap_time_over_the_lapping_episodes_only():
  out = dict(
    eval_return=jnp.array([1.0, 2.0, 6.0]),
    eval_laps=jnp.array([1.0, 0.0, 1.0]),
    eval_lap_time=jnp.array([150.0, 0.0, 170.0]),
  )
  means = jax.device_get(evaluator.episode_means(out))
  assert means["eval_return"] == 3.0 and means["eval_laps"] == pytest.approx(2 / 3)
  assert means["eval_lap_time"] == 160.0
  none = dict(out, eval_lap_time=jnp.zeros(3))
  assert float(evaluator.episode_means(none)["eval_lap_time"]) == 0.0


@pytest.mark.parametrize(
  "overrides, field",
  [
    (dict(brake_anneal=1), "brake_anneal"),
    (dict(brake_anneal=True, noise_start=0.0), "brake_anneal"),
    (dict(steps=0), "steps"),
    (dict(num_envs=0), "num_envs"),
    (dict(batch_size=100_000), "batch_size"),
    (dict(algo="ppo"), "algo"),
    (dict(dropout="block"), "dropout"),
    (dict(dropout_probs=(0.5, 0.5)), "dropout_probs"),
    (dict(sensors="physical,sonar"), "sensor"),
    (dict(updates_per_step=0), "updates_per_step"),
    (dict(aux_weight=0.5, dropout="none"), "aux_weight"),
    (dict(warmup_steps=10**9), "warmup_steps"),
    (dict(buffer_capacity=8), "buffer_capacity"),
    (dict(seeds=0), "seeds"),
    (dict(n_step=0), "n_step"),
    (dict(brake_prob=1.5), "brake_prob"),
    (dict(start_speed_max=90.0), "start_speed_max"),
    (dict(grad_clip=-1.0), "grad_clip"),
    (dict(eval_episodes=0), "eval_episodes"),
    (dict(lr_decay_updates=-1), "lr_decay_updates"),
    (dict(simultaneous_updates=1), "simultaneous_updates"),
    (dict(stop_when_lapped=1), "stop_when_lapped"),
    (dict(stop_when_lapped=True, eval_every=0), "stop_when_lapped"),
    (dict(stop_patience=-1), "stop_patience"),
    (dict(stop_patience=2, eval_every=0), "stop_patience"),
    (dict(algo="naf", simultaneous_updates=True), "simultaneous_updates"),
  ],
)
def test_config_validation_names_the_field(overrides, field):
  with pytest.raises(ValueError, match=field):
    presets.resolve("smoke", **overrides)


def test_unknown_preset_and_field():
  with pytest.raises(ValueError, match="config must be one of"):
    presets.resolve("huge")
  with pytest.raises(ValueError, match="unknown config field"):
    presets.resolve("smoke", learning_rate=1.0)


def test_presets_validate_and_record_round_trips():
  for name, preset in presets.PRESETS.items():
    preset.validate()
  assert presets.PAPER.batch_size == 16
  assert (presets.PAPER.agent.actor_lr, presets.PAPER.agent.critic_lr) == (1e-4, 1e-3)
  record = json.loads(json.dumps(config_lib.run_record(presets.CPU_DEFAULT, TRACK, "cpu-default")))
  assert record["track"]["name"] == "tiny" and len(record["track"]["points"]) == len(TRACK["points"])
  config, track_json = config_lib.from_record(record)
  assert config == presets.CPU_DEFAULT and track_json == TRACK
  del record["agent"]["critic_dropout"]  # a run recorded before the field existed masked its critic
  assert config_lib.from_record(record)[0].agent.critic_dropout is True


def test_laser_only_runs_of_the_cpu_presets_take_four_updates_of_128_per_step():
  for name, gamma in (("cpu-default", 0.995), ("cpu-naf", 0.97)):  # DDPG's laser policy looks further ahead
    config = presets.resolve(name, sensors="laser")
    assert (config.batch_size, config.updates_per_step, config.gamma) == (128, 4, gamma), name
    assert config.stop_patience == 0 and config.stop_when_lapped, name  # it trains until every start laps
    for sensors in ("physical", "physical,laser", "physical,laser,camera", "laser,camera", "camera"):
      config = presets.resolve(name, sensors=sensors)
      assert (config.batch_size, config.updates_per_step, config.gamma) == (16, 1, 0.97), (name, sensors)
      assert config.stop_patience == presets.PRESETS[name].stop_patience, (name, sensors)
    config = presets.resolve(name, sensors="laser", batch_size=32, gamma=0.9)  # an override wins, field by field
    assert (config.batch_size, config.updates_per_step, config.gamma) == (32, 4, 0.9)
  assert (presets.resolve("smoke").batch_size, presets.resolve("smoke").updates_per_step) == (64, 2)  # its own


def test_cli_beyond_the_paper_flags_reach_the_config(tmp_path):
  from mjx_racer import cli

  args = cli.build_parser().parse_args(
    [
      "train",
      "--config",
      "smoke",
      "--twin-critic",
      "--target-noise",
      "0.2",
      "--target-batch-stats",
      "--asynchronous",
      "--brake-anneal",
      "--eval-episodes",
      "4",
      "--eval-every",
      "800",
      "--out",
      str(tmp_path / "r"),
    ]
  )
  config = train_cli.resolve_args(args)[0]
  assert config.eval_episodes == 4 and config.eval_every == 800
  assert config.agent.twin_critic is True and config.agent.target_noise == 0.2
  assert config.agent.target_batch_stats is True and config.asynchronous is True and config.brake_anneal is True
  args = cli.build_parser().parse_args(["train", "--config", "smoke", "--out", str(tmp_path / "r")])
  assert train_cli.resolve_args(args)[0].agent.twin_critic is False  # the preset's value is kept
  argv = [
    "train",
    "--config",
    "smoke",
    "--mask-input",
    "--shared-encoder",
    "--config-critic",
    "--out",
    str(tmp_path / "r"),
  ]
  config = train_cli.resolve_args(cli.build_parser().parse_args(argv))[0]
  assert config.agent.mask_input is True and config.agent.shared_encoder is True and config.agent.config_critic is True
  assert config_lib.from_dict(config_lib.to_dict(config)) == config
  for name in ("mask_input", "shared_encoder", "config_critic"):  # older config.json files stay valid
    assert name not in config_lib.to_dict(presets.SMOKE)["agent"]
  argv = ["train", "--config", "smoke", "--sensors", "physical,laser,camera", "--camera-shift", "3"]
  config = train_cli.resolve_args(cli.build_parser().parse_args(argv + ["--out", str(tmp_path / "r")]))[0]
  assert config.camera_shift == 3 and "camera_shift" not in config_lib.to_dict(presets.SMOKE)
  argv = [
    "train",
    "--config",
    "smoke",
    "--distill-updates",
    "10",
    "--distill-config-teachers",
    "physical=a,laser=b:best",
    "--distill-teacher-rings",
    "--distill-frozen",
    "laser",
  ]
  config = train_cli.resolve_args(cli.build_parser().parse_args(argv + ["--out", str(tmp_path / "r")]))[0]
  assert config.distill_config_teachers == ("physical=a", "laser=b:best") and config.distill_teacher_rings
  assert config.distill_frozen == ("laser",)


@pytest.mark.parametrize(
  "argv, needle",
  [
    (["--config", "smoke", "--num-envs", "0"], "num_envs"),
    (["--config", "smoke", "--sensors", "physical,sonar"], "sonar"),
    (["--config", "smoke", "--n-step", "0"], "n_step"),
    (["--config", "smoke", "--brake-prob", "1.5"], "brake_prob"),
    (["--config", "smoke", "--camera-shift", "2"], "camera_shift"),  # smoke has no camera
    (["--config", "smoke", "--algo", "naf", "--twin-critic"], "DDPG options"),
    (["--resume", "/nonexistent/run"], "config.json"),
    (["--config", "smoke", "--distill-config-teachers", "physical=runs/p"], "distill_updates > 0"),
    (["--config", "smoke", "--distill-updates", "10", "--distill-frozen", "camera"], "distill_frozen"),
    (
      ["--config", "smoke", "--distill-updates", "10", "--distill-config-teachers", "physical=/nonexistent/p"],
      "nonexistent",
    ),
  ],
)
def test_cli_errors_exit_2_with_one_line(tmp_path, capsys, argv, needle):
  """`mjx-racer train ARGV` in this process (test_reliability runs one in a fresh interpreter): status 2,
  one stderr line, no run folder."""
  from mjx_racer import cli

  out = [] if "--resume" in argv else ["--out", str(tmp_path / "r")]
  try:
    code = cli.main(["train", *out, *argv])
  except SystemExit as e:  # argparse's errors
    code = e.code
  lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
  assert code == 2, lines
  assert len(lines) == 1 and needle in lines[0], lines
  assert not (tmp_path / "r").exists()
