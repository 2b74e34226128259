"""Tests for the distillation of the all-sensor policy into the Sensor Dropout sub-policies
(mjx_racer.learn.distill), its configuration and its place at the end of a run."""

import dataclasses
import json

import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.learn import agents, distill, replay, sensor_dropout
from mjx_racer.sim.track import load_track
from mjx_racer.evaluation.policy import load_policy
from mjx_racer.training import checkpoint, config as config_lib, loop, presets, run_folder, step
from mjx_racer.training import teachers as teachers_lib
from mjx_racer.training.sharding import over_seeds
from mjx_racer.training import trainer as trainer_lib

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import distill_run  # noqa: E402

TRACK = load_track("tiny").to_json()
# The smoke preset's device-side settings with a short run: the compile test_train.py shares.
SHORT = dataclasses.replace(presets.SMOKE, steps=3_200, log_every=800, eval_every=1_600, checkpoint_every=1_600)
UNIFORM = sensor_dropout.config_probs(2)
SHORT_AGENT = agents.make_agent(SHORT.agent, SHORT.sensors)


@pytest.fixture(scope="module")
def trained():
  """(agent, seed 0's train state, its replay ring) after four chunks of the smoke preset."""
  trainer = trainer_lib.make_trainer(SHORT, json.dumps(TRACK, sort_keys=True))
  carry = trainer.init(np.asarray(jax.random.split(jax.random.PRNGKey(0), SHORT.seeds)))
  for c in range(4):
    carry, _ = trainer.chunk(carry, np.int32(c))
  one = jax.tree_util.tree_map(lambda x: x[0], (carry.train_state, carry.buffer))
  return trainer.agent, *one


def _errors(agent, state, obs, teacher_state):
  """(N,) mean squared action error of every configuration of `state` against the all-sensor one
  of `teacher_state` on `obs`."""
  b, m = obs["physical"].shape[0], len(agent.sensors)
  teacher = agent.act_batch(teacher_state, obs, sensor_dropout.all_on(b, m))
  rows = sensor_dropout.dropping_configs(m)
  return np.array(
    [
      float(jnp.mean(jnp.sum(jnp.square(agent.act_batch(state, obs, jnp.broadcast_to(row, (b, m))) - teacher), -1)))
      for row in rows
    ]
  )


def _replay_count(run_dir: str) -> int:
  """Seed 0's replay inserts in RUN/checkpoint.npz."""
  path = os.path.join(run_dir, checkpoint.FILENAME)
  paths = checkpoint.read_manifest(path)["paths"]
  with np.load(path) as data:
    return int(data[f"leaf_{paths.index('.buffer.count'):05d}"][0])


def _test_states(buffer):
  return replay.sample(buffer, jax.random.PRNGKey(99), 256).obs


def test_distillation_teaches_every_sub_policy_the_all_sensor_actions(trained):
  agent, state, buffer = trained
  obs = _test_states(buffer)
  before = _errors(agent, state, obs, state)
  after_state, loss = jax.jit(distill.make_distill(agent, UNIFORM, 300, 64, 1e-3))(state, buffer, jax.random.PRNGKey(1))
  after = _errors(agent, after_state, obs, state)
  assert before[-1] == 0.0 and before[0] > 0.1 and before[1] > 1e-3
  assert after[0] < 0.75 * before[0] and after[1] < 0.5 * before[1], (before, after)  # physical, laser alone
  assert after[-1] < 0.1 * before[0]  # the all-sensor policy stays near the teacher it was
  assert loss.shape == (300, 3) and np.all(np.nanmean(loss[-30:], 0) < np.nanmean(loss[:30], 0))


def test_the_throttle_expectile_is_the_squared_error_at_one_half_and_lowers_the_throttle_below():
  """Against teachers that brake (-1) and accelerate (+1) from the same student input, the constant
  throttle of least loss is their tau-expectile, 2 tau - 1; steering keeps the squared error."""
  error = jnp.array([[0.3, -0.5], [-0.2, 0.4]])
  np.testing.assert_allclose(distill.action_loss(error), jnp.sum(jnp.square(error), -1))
  np.testing.assert_allclose(distill.action_loss(error, 0.25), [0.09 + 0.25 * 0.5, 0.04 + 0.16 * 1.5])
  grid = np.linspace(-1, 1, 401)
  targets = jnp.array([[0.0, -1.0], [0.0, 1.0]])
  for tau in (0.5, 0.25, 0.1):
    loss = [float(jnp.mean(distill.action_loss(jnp.array([[0.0, f]]) - targets, tau))) for f in grid]
    assert grid[int(np.argmin(loss))] == pytest.approx(2 * tau - 1, abs=0.01), tau
  with pytest.raises(ValueError, match="throttle_expectile"):
    distill.make_distill(
      agents.make_agent(agents.AgentConfig(dropout="sensor", hidden=16), ("physical",)), [1.0], 5, 16, 1e-3, 1.0
    )


def test_a_lower_throttle_expectile_teaches_the_sub_policies_a_lower_throttle(trained):
  """The physical sub-policy distilled with tau 0.2 throttles less, and above the teacher from
  fewer states, than with the squared error."""
  agent, state, buffer = trained
  obs, key = _test_states(buffer), jax.random.PRNGKey(1)
  b, m = obs["physical"].shape[0], len(agent.sensors)
  physical = jnp.broadcast_to(jnp.asarray(sensor_dropout.dropping_configs(m))[0], (b, m))
  teacher = agent.act_batch(state, obs, sensor_dropout.all_on(b, m))[:, 1]
  accel, above = {}, {}
  for tau in (0.5, 0.2):
    after, _ = jax.jit(distill.make_distill(agent, UNIFORM, 300, 64, 1e-3, tau))(state, buffer, key)
    student = agent.act_batch(after, obs, physical)[:, 1]
    accel[tau], above[tau] = float(jnp.mean(student)), float(jnp.mean(student > teacher))
  assert accel[0.2] < accel[0.5] and above[0.2] < above[0.5] - 0.05, (accel, above)


PHYSICAL_AGENT = agents.make_agent(dataclasses.replace(SHORT.agent, dropout="none"), ("physical",))


def test_a_configuration_teacher_teaches_its_configuration_and_no_other(trained):
  """With a physical-sensor policy as the teacher of configuration 0 (physical alone), the physical
  sub-policy learns that policy's actions, not the all-sensor ones; laser alone still learns the
  all-sensor policy's."""
  agent, state, buffer = trained
  obs, key = _test_states(buffer), jax.random.PRNGKey(1)
  b = obs["physical"].shape[0]
  own_state = PHYSICAL_AGENT.init(jax.random.PRNGKey(5))
  own = PHYSICAL_AGENT.act_batch(own_state, obs, sensor_dropout.all_on(b, 1))
  rows = jnp.asarray(sensor_dropout.dropping_configs(2))
  error = lambda s, row, target: float(
    jnp.mean(jnp.sum(jnp.square(agent.act_batch(s, obs, jnp.broadcast_to(row, (b, 2))) - target), -1))
  )
  teacher = agent.act_batch(state, obs, sensor_dropout.all_on(b, 2))
  taught = {}
  for name, teachers, states in (("all", (), ()), ("own", ((0, PHYSICAL_AGENT),), (own_state,))):
    taught[name], _ = jax.jit(distill.make_distill(agent, UNIFORM, 300, 64, 1e-3, teachers=teachers))(
      state, buffer, key, states
    )
  assert float(jnp.mean(jnp.sum(jnp.square(own - teacher), -1))) > 0.1  # the two teachers differ
  assert error(taught["own"], rows[0], own) < 0.5 * error(taught["all"], rows[0], own)
  assert error(taught["own"], rows[0], teacher) > 2 * error(taught["all"], rows[0], teacher)
  laser = error(taught["own"], rows[1], teacher)
  assert laser < 0.5 * error(state, rows[1], teacher) and laser < 0.1 * error(taught["own"], rows[1], own)
  with pytest.raises(ValueError, match="does not keep"):  # laser alone cannot learn a physical policy
    distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, teachers=((1, PHYSICAL_AGENT),))
  with pytest.raises(ValueError, match="not the all-sensor one"):
    distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, teachers=((2, PHYSICAL_AGENT),))
  with pytest.raises(ValueError, match="as many train states"):
    distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, teachers=((0, PHYSICAL_AGENT),))(state, buffer, key)


def _physical_ring(buffer, shift: float):
  """`buffer` as the ring of a physical-sensor run whose physical readings are shifted by `shift`."""
  return dataclasses.replace(
    buffer,
    frames={"physical": buffer.frames["physical"] + shift},
    history={k: v for k, v in buffer.history.items() if k == "physical"},
    stack_depths=tuple((k, d) for k, d in buffer.stack_depths if k == "physical"),
  )


def test_a_teacher_ring_teaches_its_configuration_on_the_teacher_runs_states(trained):
  """With teacher_rings, the physical sub-policy learns its teacher's actions on states of the
  teacher's ring (here: physical readings the run's own ring never holds), so its error there
  falls below the one it has when it learns on the run's ring; laser alone still learns on the
  run's ring, as before."""
  agent, state, buffer = trained
  ring, key = _physical_ring(buffer, 2.0), jax.random.PRNGKey(1)
  theirs = replay.sample(ring, jax.random.PRNGKey(98), 256).obs
  theirs = {"physical": theirs["physical"], "laser": jnp.zeros_like(_test_states(buffer)["laser"])}
  own_state = PHYSICAL_AGENT.init(jax.random.PRNGKey(5))
  teachers = ((0, PHYSICAL_AGENT),)
  make = lambda: jax.jit(distill.make_distill(agent, UNIFORM, 300, 64, 1e-3, teachers=teachers))
  taught = {"own ring": make()(state, buffer, key, (own_state,))[0]}
  taught["teacher ring"] = make()(state, buffer, key, (own_state,), (ring,))[0]
  b, rows = 256, jnp.asarray(sensor_dropout.dropping_configs(2))
  target = PHYSICAL_AGENT.act_batch(own_state, theirs, sensor_dropout.all_on(b, 1))
  error = lambda s, obs, row, goal: float(
    jnp.mean(jnp.sum(jnp.square(agent.act_batch(s, obs, jnp.broadcast_to(row, (b, 2))) - goal), -1))
  )
  assert error(taught["teacher ring"], theirs, rows[0], target) < 0.5 * error(
    taught["own ring"], theirs, rows[0], target
  )
  obs = _test_states(buffer)
  teacher = agent.act_batch(state, obs, sensor_dropout.all_on(b, 2))
  laser = [error(taught[k], obs, rows[1], teacher) for k in ("own ring", "teacher ring")]
  assert laser[1] < 0.5 * error(state, obs, rows[1], teacher) and laser[1] < 2 * laser[0]
  # ring_steps: 4 steps on the ring alone after each step, so 60 steps teach the physical
  # sub-policy more than 60 steps of its share of the batch alone
  short = {
    n: jax.jit(distill.make_distill(agent, UNIFORM, 60, 64, 1e-3, teachers=teachers, ring_steps=n))(
      state, buffer, key, (own_state,), (ring,)
    )[0]
    for n in (0, 4)
  }
  assert error(short[4], theirs, rows[0], target) < 0.5 * error(short[0], theirs, rows[0], target)
  with pytest.raises(ValueError, match="needs configuration teachers"):
    distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, ring_steps=2)
  with pytest.raises(ValueError, match="ring_steps needs them"):
    distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, teachers=teachers, ring_steps=8)(state, buffer, key, (own_state,))
  step = distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, teachers=teachers)
  with pytest.raises(ValueError, match="and rings"):
    step(state, buffer, key, (own_state,), (ring, ring))
  wide = dataclasses.replace(ring, frames={"physical": jnp.concatenate([ring.frames["physical"]] * 2, -1)})
  with pytest.raises(ValueError, match="physical observations"):
    step(state, buffer, key, (own_state,), (wide,))


def test_a_frozen_extractor_stays_as_it_is_and_the_layers_after_it_still_learn(trained):
  """distill_frozen: no gradient reaches the frozen sensor's convolutions and batch-norm affine
  parameters, while the sub-policies still learn the teacher's actions in the layers after them."""
  agent, state, buffer = trained
  obs = _test_states(buffer)
  after, loss = jax.jit(distill.make_distill(agent, UNIFORM, 300, 64, 1e-3, frozen=("laser",)))(
    state, buffer, jax.random.PRNGKey(1)
  )
  same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(*map(jax.tree_util.tree_leaves, (a, b))))
  assert same(after.params["actor"]["laser"], state.params["actor"]["laser"])
  assert not same(after.params["actor"]["fc0"], state.params["actor"]["fc0"])
  before_err, after_err = _errors(agent, state, obs, state), _errors(agent, after, obs, state)
  assert after_err[0] < 0.75 * before_err[0] and after_err[1] < 0.5 * before_err[1], (before_err, after_err)
  assert np.all(np.nanmean(loss[-30:], 0) < np.nanmean(loss[:30], 0))
  for frozen in (("physical",), ("camera",)):  # no extractor / not a sensor of the agent
    with pytest.raises(ValueError, match="frozen"):
      distill.make_distill(agent, UNIFORM, 5, 16, 1e-3, frozen=frozen)
  shared = agents.make_agent(dataclasses.replace(SHORT.agent, shared_encoder=True), SHORT.sensors)
  with pytest.raises(ValueError, match="frozen.*shared encoder"):  # the actor reads the critic's extractors
    distill.make_distill(shared, UNIFORM, 2, 16, 1e-3, frozen=("laser",))(
      shared.init(jax.random.PRNGKey(6)), buffer, jax.random.PRNGKey(7)
    )


def test_distillation_changes_the_policy_network_only(trained):
  agent, state, buffer = trained
  after, _ = jax.jit(distill.make_distill(agent, UNIFORM, 5, 32, 1e-3))(state, buffer, jax.random.PRNGKey(2))
  moved = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(*map(jax.tree_util.tree_leaves, (a, b))))
  assert moved(after.params["actor"], state.params["actor"])
  for name in ("target_params", "opt_state", "bn_state", "target_bn_state", "step"):
    assert not moved(getattr(after, name), getattr(state, name)), name
  assert not moved(after.params["critic"], state.params["critic"])


def test_a_naf_agent_distils_its_mu_network(trained):
  _, _, buffer = trained
  agent = agents.make_agent(agents.AgentConfig(algo="naf", dropout="sensor", hidden=16), ("physical", "laser"))
  assert agent.policy_net == "mu"
  state = agent.init(jax.random.PRNGKey(3))
  after, _ = jax.jit(distill.make_distill(agent, UNIFORM, 3, 16, 1e-3))(state, buffer, jax.random.PRNGKey(4))
  changed = [not np.array_equal(x, y) for x, y in zip(*map(jax.tree_util.tree_leaves, (after.params, state.params)))]
  mu_leaves = len(jax.tree_util.tree_leaves(state.params["mu"]))
  names = sorted(state.params)
  assert names.index("mu") == 0 and any(changed[:mu_leaves]) and not any(changed[mu_leaves:])


def test_the_reported_loss_is_the_error_of_the_configurations_drawn(trained):
  agent, state, buffer = trained
  key = jax.random.PRNGKey(5)
  _, loss = jax.jit(distill.make_distill(agent, UNIFORM, 1, 64, 1e-3))(state, buffer, key)
  key_sample, key_mask = jax.random.split(jax.random.split(key, 1)[0])
  obs = replay.sample(buffer, key_sample, 64).obs
  index = np.asarray(sensor_dropout.sample_config_indices(key_mask, jnp.asarray(UNIFORM), 64))
  teacher = agent.act_batch(state, obs, sensor_dropout.all_on(64, 2))
  masks = jnp.asarray(sensor_dropout.dropping_configs(2))[index]
  sq = np.asarray(jnp.sum(jnp.square(agent.act_batch(state, obs, masks) - teacher), -1))
  for j in range(3):
    np.testing.assert_allclose(loss[0, j], sq[index == j].mean(), rtol=1e-5)


def test_bad_arguments_and_configs_raise():
  agent = agents.make_agent(agents.AgentConfig(dropout="sensor", hidden=16), ("physical", "laser"))
  for args in ((0, 16, 1e-3), (5, 0, 1e-3), (5, 16, 0.0)):
    with pytest.raises(ValueError, match="updates and batch_size"):
      distill.make_distill(agent, UNIFORM, *args)
  ok = dataclasses.replace(SHORT, distill_updates=10)
  assert ok.validate() is ok
  bad = {
    "distill_updates": dict(distill_updates=-1),
    "distill_batch_size": dict(distill_updates=10, distill_batch_size=10**6),
    "distill_lr": dict(distill_updates=10, distill_lr=float("nan")),
    "distill_throttle_expectile": dict(distill_updates=10, distill_throttle_expectile=1.0),
    "distill_teacher": dict(distill_updates=10, distill_teacher="first"),
    "distill_rounds": dict(distill_updates=10, distill_rounds=3),  # 10 steps do not split into 3 rounds
    "distill_collect_steps": dict(distill_updates=10, distill_rounds=2, distill_collect_steps=0),
  }
  for field, change in bad.items():
    with pytest.raises(ValueError, match=field):
      dataclasses.replace(SHORT, **change).validate()
  no_dropout = dataclasses.replace(ok, agent=dataclasses.replace(ok.agent, dropout="none"))
  with pytest.raises(ValueError, match="distill_updates.*Sensor Dropout"):
    no_dropout.validate()
  with pytest.raises(ValueError, match="distill_teacher.*eval_every"):
    dataclasses.replace(ok, distill_teacher="best", eval_every=0).validate()
  with pytest.raises(ValueError, match="distill_updates.*asynchronous"):
    dataclasses.replace(ok, asynchronous=True).validate()
  with pytest.raises(ValueError, match="distill_updates.*two sensors"):  # one sensor: nothing to distil into
    dataclasses.replace(ok, sensors=("laser",)).validate()
  assert config_lib.from_dict(config_lib.to_dict(dataclasses.replace(ok, distill_lr=1e-3))) == dataclasses.replace(
    ok, distill_lr=1e-3
  )
  assert "distill_updates" not in config_lib.to_dict(SHORT)  # earlier runs' records stay valid
  assert "distill_rounds" not in config_lib.to_dict(ok)
  two = dataclasses.replace(ok, distill_rounds=2, distill_collect_steps=7)
  assert config_lib.from_dict(config_lib.to_dict(two)) == two
  assert "distill_config_teachers" not in config_lib.to_dict(ok)
  own = dataclasses.replace(ok, distill_config_teachers=("physical=runs/p", "laser=runs/l:best"))
  assert own.validate() is own and config_lib.from_dict(config_lib.to_dict(own)) == own
  ringed = dataclasses.replace(own, distill_teacher_rings=True)
  assert "distill_teacher_rings" not in config_lib.to_dict(own)
  assert config_lib.from_dict(config_lib.to_dict(ringed)) == ringed
  with pytest.raises(ValueError, match="distill_teacher_rings"):
    dataclasses.replace(ok, distill_teacher_rings=True).validate()  # no teacher to read a ring of
  more = dataclasses.replace(ringed, distill_ring_steps=4)
  assert config_lib.from_dict(config_lib.to_dict(more)) == more
  frozen = dataclasses.replace(ok, distill_frozen=("laser",))
  assert "distill_frozen" not in config_lib.to_dict(ok) and config_lib.from_dict(config_lib.to_dict(frozen)) == frozen
  for bad in (("physical",), ("camera",), ["laser"]):
    with pytest.raises(ValueError, match="distill_frozen"):
      dataclasses.replace(ok, distill_frozen=bad).validate()
  for bad in (
    dataclasses.replace(own, distill_ring_steps=4),
    dataclasses.replace(ringed, distill_ring_steps=-1),
  ):
    with pytest.raises(ValueError, match="distill_ring_steps"):
      bad.validate()
  for teachers, message in (
    (("physical=runs/p",), "distill_updates > 0"),
    (["physical=runs/p"], "a tuple"),
    (("physical",), "SUBSET=RUN"),
    (("radar=runs/p",), "unknown sensor"),
    (("physical+laser=runs/p",), "drop a sensor"),
    (("physical=runs/p", "physical=runs/q"), "one teacher per configuration"),
  ):
    base = SHORT if message == "distill_updates > 0" else ok
    with pytest.raises(ValueError, match=f"distill_config_teachers.*{message}|{message}"):
      dataclasses.replace(base, distill_config_teachers=teachers).validate()


def test_a_collection_stores_the_steps_the_sub_policies_drive():
  """step.make_collect: fresh episodes, each under a configuration of P, driven by the policy (no
  noise here) and stored in the ring; the train state is left as it is."""
  config = dataclasses.replace(SHORT, noise_end=0.0, brake_prob=0.0)
  trainer = trainer_lib.make_trainer(config, json.dumps(TRACK, sort_keys=True))
  collect = jax.jit(over_seeds(step.make_collect(config, trainer.agent, trainer.env, trainer.layout, 20), 1))
  start = trainer.init(np.asarray(jax.random.split(jax.random.PRNGKey(3), 1)))
  start = dataclasses.replace(start, episodes=start.episodes + 5)  # a count the collection adds to
  one = lambda c: jax.tree_util.tree_map(lambda x: np.asarray(x[0]), c)
  before, after = one(start), one(collect(start))
  assert after.buffer.count == before.buffer.count + 20
  assert all(
    np.array_equal(x, y) for x, y in zip(*map(jax.tree_util.tree_leaves, (before.train_state, after.train_state)))
  )
  slot = int(before.buffer.insert_pos)
  assert after.buffer.is_first[slot].all()  # every env started a new episode
  rows = {tuple(r) for r in sensor_dropout.dropping_configs(2)}
  assert all(tuple(m) in rows for m in after.mask)
  kept = after.episodes == before.episodes  # envs still in their first collected episode: mask = its mask
  assert kept.any()
  frames = after.buffer.frames
  obs = {"physical": frames["physical"][slot], "laser": np.repeat(frames["laser"][slot][:, None], 4, axis=1)}
  policy = np.asarray(trainer.agent.act_batch(after.train_state, obs, jnp.asarray(after.mask)))
  np.testing.assert_allclose(after.buffer.action[slot][kept], policy[kept], atol=1e-6)


def test_a_run_with_distillation_checkpoints_the_distilled_policy(tmp_path, capsys, monkeypatch):
  config = dataclasses.replace(SHORT, distill_updates=20)
  runs = {}
  for name, c in (("plain", SHORT), ("distilled", config)):
    run_dir = str(tmp_path / name)
    assert loop.run(c, TRACK, run_dir) == 0
    runs[name] = load_policy(run_dir).train_state
  err = capsys.readouterr().err
  assert "distilled in" in err and "physical+laser" in err
  plain, distilled = runs["plain"], runs["distilled"]
  same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(*map(jax.tree_util.tree_leaves, (a, b))))
  assert same(plain.params["critic"], distilled.params["critic"])  # training itself is the same
  assert not same(plain.params["actor"], distilled.params["actor"])
  # distilling the finished plain run afterwards gives the run that distilled at its end
  after = str(tmp_path / "after")
  lines = distill_run.distill_run(str(tmp_path / "plain"), after, 20, SHORT.distill_batch_size, SHORT.distill_lr)
  assert lines[0].startswith("distilled in") and len(lines) == 1 + 3
  assert same(load_policy(after).train_state, distilled)
  assert run_folder.read_run(after)[0] == config
  # two rounds: the students drive 10 steps between them, stored in the ring, and the result differs
  rounds = str(tmp_path / "rounds")
  lines = distill_run.distill_run(
    str(tmp_path / "plain"), rounds, 20, 128, SHORT.distill_lr, rounds=2, collect_steps=10
  )
  assert len(lines) == 1 + 3 and not same(load_policy(rounds).train_state.params["actor"], distilled.params["actor"])
  assert _replay_count(rounds) == _replay_count(after) + 10
  # distill_teacher="best": the best evaluation's train state, its actor distilled. The
  # evaluations' returns are set to fall, so the best is the first (1,600 env steps), not the last.
  best_config = dataclasses.replace(config, distill_teacher="best")
  real = trainer_lib.make_trainer(best_config, json.dumps(TRACK, sort_keys=True))
  calls = []

  def evaluate(state):
    calls.append(len(calls))
    result = dict(real.evaluate(state))
    return dict(result, eval_return=jnp.full_like(result["eval_return"], 100.0 - len(calls)))

  best_dir = str(tmp_path / "best")
  monkeypatch.setattr(trainer_lib, "make_trainer", lambda *a, **k: dataclasses.replace(real, evaluate=evaluate))
  assert loop.run(best_config, TRACK, best_dir) == 0 and len(calls) == 2
  assert "distilling the best" in capsys.readouterr().err
  teacher, taught = load_policy(best_dir, which="best"), load_policy(best_dir).train_state
  assert teacher.evaluation["env_steps"] == 1_600
  teacher = teacher.train_state
  assert same(teacher.params["critic"], taught.params["critic"]) and same(teacher.bn_state, taught.bn_state)
  assert not same(taught.params["critic"], plain.params["critic"])  # not the state where training stopped
  assert not same(teacher.params["actor"], taught.params["actor"])
  # distill_run --teacher best: a best.npz that holds another train state is the one distilled
  swapped = str(tmp_path / "swapped")
  shutil.copytree(str(tmp_path / "plain"), swapped)
  other = SHORT_AGENT.init(jax.random.PRNGKey(7))
  best_path = os.path.join(swapped, checkpoint.BEST_FILENAME)
  stacked = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], other)  # the one seed's
  checkpoint.save(best_path, stacked, checkpoint.read_manifest(best_path)["meta"])
  distill_run.distill_run(swapped, str(tmp_path / "swapped-d"), 20, 128, 3e-4, teacher="best")
  taught = load_policy(str(tmp_path / "swapped-d")).train_state
  assert same(taught.params["critic"], other.params["critic"]) and not same(
    taught.params["critic"], plain.params["critic"]
  )
  with pytest.raises(ValueError, match="exists"):
    distill_run.distill_run(str(tmp_path / "plain"), after, 20, 128, 3e-4)
  with pytest.raises(ValueError, match="not a training run"):
    distill_run.distill_run(str(tmp_path), str(tmp_path / "x"), 20, 128, 3e-4)
  # --config-teacher physical=TEACHER:best: the physical sub-policy learns the teacher run's policy
  monkeypatch.undo()  # the real make_trainer again
  teacher_dir = _physical_run(tmp_path / "teacher", SHORT.seeds)
  own_dir = str(tmp_path / "own")
  text = f"physical={teacher_dir}:best"
  assert config_lib.parse_config_teacher(text) == (("physical",), teacher_dir, "best")
  assert config_lib.parse_config_teacher("laser+physical=a:b")[:2] == (("physical", "laser"), "a:b")
  lines = distill_run.distill_run(str(tmp_path / "plain"), own_dir, 50, 128, 1e-3, config_teachers=[text])
  assert "its teacher" in lines[0] and lines[1].endswith(f"(teacher {teacher_dir}:best)") and "teacher" not in lines[2]
  env = load_policy(str(tmp_path / "plain")).make_env()
  obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(8), 64)).obs
  own = PHYSICAL_AGENT.act_batch(load_policy(teacher_dir, which="best").train_state, obs, sensor_dropout.all_on(64, 1))
  physical = jnp.broadcast_to(jnp.asarray(sensor_dropout.dropping_configs(2))[0], (64, 2))
  gap = lambda run: float(
    jnp.mean(jnp.square(SHORT_AGENT.act_batch(load_policy(run).train_state, obs, physical) - own))
  )
  assert gap(own_dir) < 0.5 * gap(str(tmp_path / "plain"))
  # a run with --distill-config-teachers ends with the same policy as distill_run gave its plain twin
  taught_config = dataclasses.replace(
    SHORT, distill_updates=50, distill_batch_size=128, distill_lr=1e-3, distill_config_teachers=(text,)
  )
  capsys.readouterr()
  assert loop.run(taught_config, TRACK, str(tmp_path / "taught")) == 0
  err = capsys.readouterr().err
  assert f"({text} of their own)" in err and f"(teacher {teacher_dir}:best)" in err
  assert same(load_policy(str(tmp_path / "taught")).train_state, load_policy(own_dir).train_state)
  # --teacher-rings: the teacher run's own ring (here the plain run's physical readings, shifted)
  with pytest.raises(ValueError, match="no checkpoint"):
    distill_run.distill_run(
      str(tmp_path / "plain"), str(tmp_path / "bad"), 5, 16, 1e-3, config_teachers=[text], teacher_rings=True
    )
  ring = _write_teacher_ring(teacher_dir, str(tmp_path / "plain"))
  ringed = str(tmp_path / "ringed")
  distill_run.distill_run(str(tmp_path / "plain"), ringed, 50, 128, 1e-3, config_teachers=[text], teacher_rings=True)
  config = run_folder.read_run(ringed)[0]
  assert config.distill_teacher_rings and same(teachers_lib.teacher_rings(config)[0], ring)
  assert not same(load_policy(ringed).train_state.params["actor"], load_policy(own_dir).train_state.params["actor"])
  # a run with the rings and ring steps ends with the policy distill_run gives its plain twin
  stepped = str(tmp_path / "stepped")
  distill_run.distill_run(
    str(tmp_path / "plain"), stepped, 50, 128, 1e-3, config_teachers=[text], teacher_rings=True, ring_steps=2
  )
  capsys.readouterr()
  ringed_config = dataclasses.replace(taught_config, distill_teacher_rings=True, distill_ring_steps=2)
  assert loop.run(ringed_config, TRACK, str(tmp_path / "ringed-run")) == 0
  assert "on their runs' replay rings" in capsys.readouterr().err
  assert same(load_policy(str(tmp_path / "ringed-run")).train_state, load_policy(stepped).train_state)
  assert not same(load_policy(stepped).train_state.params["actor"], load_policy(ringed).train_state.params["actor"])
  for text, message in (
    (f"laser={teacher_dir}", "does not keep"),
    (f"physical={tmp_path / 'none'}", "config.json"),
    (f"physical={_physical_run(tmp_path / 'two', 2)}", "it has 2"),
  ):
    with pytest.raises(ValueError, match=message):
      distill_run.distill_run(
        str(tmp_path / "plain"),
        str(tmp_path / "bad"),
        5,
        16,
        1e-3,
        config_teachers=[text],
      )


def _physical_run(path, seeds: int) -> str:
  """A run folder of a physical-sensor policy with `seeds` seeds: its record and a best.npz of
  freshly initialised train states (what a configuration teacher reads)."""
  config = dataclasses.replace(SHORT, sensors=("physical",), seeds=seeds, agent=PHYSICAL_AGENT.config).validate()
  os.makedirs(path)
  run_folder.write_record(str(path), config_lib.run_record(config, TRACK, "smoke"))
  states = [PHYSICAL_AGENT.init(jax.random.PRNGKey(20 + k)) for k in range(seeds)]
  stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *states)
  meta = dict(sensors=["physical"], algo=config.agent.algo, best=[{}] * seeds)
  checkpoint.save(os.path.join(str(path), checkpoint.BEST_FILENAME), stacked, meta)
  return str(path)


def _write_teacher_ring(teacher_dir: str, run_dir: str):
  """Writes teacher_dir/checkpoint.npz: a carry of the teacher's config whose replay ring is
  run_dir's, its physical readings shifted by 1; returns that ring."""
  teacher = run_folder.read_run(teacher_dir)[0]
  shapes = lambda c: run_folder.carry_shapes(trainer_lib.make_trainer(c, json.dumps(TRACK, sort_keys=True)), c)
  own, _ = checkpoint.load(os.path.join(run_dir, checkpoint.FILENAME), shapes(SHORT).buffer, prefix=".buffer")
  ring = _physical_ring(own, 1.0)
  carry = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), shapes(teacher))
  checkpoint.save(os.path.join(teacher_dir, checkpoint.FILENAME), dataclasses.replace(carry, buffer=ring), {})
  return ring


def test_the_presets_distil_only_where_it_applies():
  assert presets.resolve("cpu-default").distill_updates == 2000
  for override in (dict(dropout="none"), dict(sensors="laser"), dict(asynchronous=True)):
    assert presets.resolve("cpu-default", **override).distill_updates == 0, override
  assert presets.resolve("cpu-default", sensors="physical,laser").distill_updates == 2000
  assert presets.resolve("cpu-default").distill_teacher == "best"
  no_eval = presets.resolve("cpu-default", eval_every=0, stop_when_lapped=False)
  assert no_eval.distill_updates == 2000 and no_eval.distill_teacher == "last"  # nothing picks a best one
  assert presets.resolve("cpu-default").stop_patience == 2 and no_eval.stop_patience == 0
  assert presets.resolve("cpu-default", stop_when_lapped=False).stop_patience == 0  # the whole budget
  assert presets.resolve("cpu-default", stop_when_lapped=False, stop_patience=3).stop_patience == 3
  assert presets.resolve("cpu-naf").stop_patience == 0 and presets.resolve("cpu-naf").distill_teacher == "best"
  assert (presets.resolve("cpu-naf").distill_batch_size, presets.resolve("cpu-default").distill_batch_size) == (64, 128)
  with pytest.raises(ValueError, match="distill_updates"):
    presets.resolve("cpu-default", dropout="none", distill_updates=100)  # asked for: an error, not ignored


def test_make_train_trains_a_physical_teacher_then_distils_every_sub_policy_on_its_ring(monkeypatch, tmp_path):
  """`make train`: a physical-sensor run first, then a preset whose run distils its best policy into
  every sub-policy of all three sensors, the physical one from that run on its ring, with ring
  steps and the camera's convolutions frozen."""
  from mjx_racer import cli
  from mjx_racer.cli import train as train_cli

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  with open(os.path.join(root, "Makefile")) as f:
    text = f.read().replace("\\\n", " ")
  lines = text.splitlines()
  target = lambda name: next(i for i, line in enumerate(lines) if line.startswith(name + ":"))
  recipe = lambda name: lines[target(name) + 1].split()
  train, teacher = recipe("train"), recipe("runs/physical/checkpoint.npz")
  assert "runs/physical/checkpoint.npz" in lines[target("train")].split()
  assert train[:2] == ["$(BIN)/mjx-racer", "train"] and train[train.index("--out") + 1] == "runs/default"
  monkeypatch.chdir(tmp_path)
  resolve = lambda argv: train_cli.resolve_args(cli.build_parser().parse_args(argv[1:]))
  teacher_config, _, teacher_dir, _, _ = resolve(teacher)
  assert teacher_config.sensors == ("physical",) and teacher_config.gamma == 0.999
  assert teacher_dir == "runs/physical" and teacher_config.stop_when_lapped
  config = resolve(train)[0]
  assert config.sensors == ("physical", "laser", "camera") and config.agent.dropout == "sensor"
  assert config.distill_updates > 0 and config.distill_teacher == "best" and config.stop_when_lapped
  assert config.distill_config_teachers == (f"physical={teacher_dir}",) and config.distill_teacher_rings
  assert config.distill_ring_steps > 0 and config.seeds == teacher_config.seeds
  assert config.distill_frozen == ("camera",) and config.checkpoint_every == 0  # the end's checkpoint only
