"""Tests for the camera-free critic and updates: critic_sensors, free_critic, split_trunk,
update_camera_free, the camera-free minibatches of the replay and TrainConfig's checks."""

import dataclasses

import jax
import numpy as np
import pytest

from mjx_racer.learn import agents, networks, replay, sensor_dropout
from mjx_racer.training import config as config_lib, presets

ALL = ("physical", "laser", "camera")
FREE = ("physical", "laser")
CONFIG = agents.AgentConfig(dropout="sensor", hidden=16, head_init_scale=1.0, critic_sensors=FREE)


def _obs(seed, batch, sensors=ALL):
  rng = np.random.default_rng(seed)
  full = dict(
    physical=rng.uniform(-50, 200, (batch, 10)).astype(np.float32),
    laser=rng.uniform(0, 100, (batch, 4, 19)).astype(np.float32),
    camera=rng.integers(0, 256, (batch, 4, 64, 64, 3)).astype(np.uint8),
  )
  return {s: full[s] for s in sensors}


def _batch(seed, batch=4, sensors=ALL):
  rng = np.random.default_rng(seed + 100)
  return replay.Transition(
    obs=_obs(seed, batch, sensors),
    action=rng.uniform(-1, 1, (batch, 2)).astype(np.float32),
    reward=np.ones(batch, np.float32),
    discount=np.full(batch, 0.97, np.float32),
    next_obs=_obs(seed + 1, batch, sensors),
    weight=np.ones(batch, np.float32),
  )


def _changed(a, b):
  """Per leaf path: whether any value differs."""
  flat_a, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(a))
  flat_b = jax.tree_util.tree_leaves(jax.device_get(b))
  return {jax.tree_util.keystr(p): not np.array_equal(x, y) for (p, x), y in zip(flat_a, flat_b)}


def test_a_sensor_missing_from_the_batch_is_a_dropped_block():
  net = networks.make_network(ALL, 2, hidden=16)
  params, bn = net.init(jax.random.PRNGKey(0))
  obs = _obs(0, 4)
  no_camera = sensor_dropout.all_on(4, 3).at[:, 2].set(False)
  full, full_bn = net.apply(params, bn, obs, no_camera, True)
  free, free_bn = net.apply(params, bn, {s: obs[s] for s in FREE}, no_camera, True)
  np.testing.assert_allclose(np.asarray(free), np.asarray(full), rtol=1e-6, atol=1e-6)
  assert _leaves_equal(free_bn["camera"], bn["camera"])  # never observed: statistics kept
  assert _leaves_equal(free_bn["laser"], full_bn["laser"])


def _leaves_equal(a, b):
  a, b = jax.device_get((a, b))
  return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_restrict_probs_conditions_on_the_allowed_sensors():
  probs = sensor_dropout.config_probs(3)
  table = sensor_dropout.dropping_configs(3)
  free = sensor_dropout.restrict_probs(probs, [True, True, False])
  assert np.isclose(free.sum(), 1.0) and np.all(free[table[:, 2]] == 0)
  np.testing.assert_allclose(free[~table[:, 2]], 1 / 3)
  with pytest.raises(ValueError, match="no configuration"):
    sensor_dropout.restrict_probs(np.eye(7)[6], [True, True, False])  # all mass on 'all three'


@pytest.mark.slow
def test_camera_free_critic_has_no_camera_and_its_update_leaves_the_camera_path_alone():
  agent = agents.make_agent(CONFIG, ALL)
  state = jax.jit(agent.init)(jax.random.PRNGKey(1))
  assert set(state.params["critic"]) >= set(FREE) and "camera" not in state.params["critic"]
  assert agent.update_camera_free is not None
  new, metrics = jax.jit(agent.update_camera_free)(state, _batch(2, sensors=FREE), jax.random.PRNGKey(3))
  assert np.isfinite(float(metrics["critic_loss"]))
  changed = _changed(state.params["actor"], new.params["actor"])
  assert not any(v for k, v in changed.items() if k.startswith("['camera']"))
  assert any(v for k, v in changed.items() if k.startswith("['laser']"))
  assert any(_changed(state.params["critic"], new.params["critic"]).values())
  assert _leaves_equal(new.bn_state["actor"]["camera"], state.bn_state["actor"]["camera"])
  # the full update trains the camera path too, with the same camera-free critic
  full, _ = jax.jit(agent.update)(state, _batch(2, batch=16), jax.random.PRNGKey(4))
  assert any(v for k, v in _changed(state.params["actor"], full.params["actor"]).items() if k.startswith("['camera']"))


@pytest.mark.slow
def test_free_critic_serves_the_camera_free_updates_and_the_full_critic_the_full_ones():
  config = dataclasses.replace(CONFIG, critic_sensors=None, free_critic=True)
  agent = agents.make_agent(config, ALL)
  state = jax.jit(agent.init)(jax.random.PRNGKey(1))
  assert "camera" in state.params["critic"] and "camera" not in state.params["free_critic"]
  assert set(state.params["free_critic"]) >= set(FREE)
  free, _ = jax.jit(agent.update_camera_free)(state, _batch(2, sensors=FREE), jax.random.PRNGKey(3))
  assert _leaves_equal(free.params["critic"], state.params["critic"])  # the full critic untouched
  assert any(_changed(state.params["free_critic"], free.params["free_critic"]).values())
  changed = _changed(state.params["actor"], free.params["actor"])
  assert not any(v for k, v in changed.items() if k.startswith("['camera']"))
  assert any(v for k, v in changed.items() if k.startswith("['laser']"))
  full, _ = jax.jit(agent.update)(state, _batch(2, batch=16), jax.random.PRNGKey(4))
  assert _leaves_equal(full.params["free_critic"], state.params["free_critic"])
  assert any(_changed(state.params["critic"], full.params["critic"]).values())
  assert any(v for k, v in _changed(state.params["actor"], full.params["actor"]).items() if k.startswith("['camera']"))


def test_free_critic_equals_a_camera_free_agent_on_the_camera_free_update():
  """The camera-free update with free_critic is the camera-free critic's update, network for network."""
  one = agents.make_agent(dataclasses.replace(CONFIG, critic_sensors=FREE), ALL)
  two = agents.make_agent(dataclasses.replace(CONFIG, critic_sensors=None, free_critic=True), ALL)
  s2 = jax.jit(two.init)(jax.random.PRNGKey(1))
  rename = lambda d: {"actor": d["actor"], "critic": d["free_critic"]}
  s1 = dataclasses.replace(
    s2,
    params=rename(s2.params),
    target_params=rename(s2.target_params),
    opt_state=rename(s2.opt_state),
    bn_state=rename(s2.bn_state),
    target_bn_state=rename(s2.target_bn_state),
  )
  batch, key = _batch(2, sensors=FREE), jax.random.PRNGKey(3)
  new1, m1 = jax.jit(one.update_camera_free)(s1, batch, key)
  new2, m2 = jax.jit(two.update_camera_free)(s2, batch, key)
  np.testing.assert_allclose(float(m1["critic_loss"]), float(m2["critic_loss"]), rtol=1e-6)
  for a, b in zip(jax.tree_util.tree_leaves(rename(new2.params)), jax.tree_util.tree_leaves(new1.params)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_camera_free_updates_draw_only_camera_free_configurations():
  agent = agents.make_agent(dataclasses.replace(CONFIG, aux_weight=0.0), ALL)
  seen = []
  real = sensor_dropout.sample_masks

  def spy(key, probs, batch):
    mask = real(key, probs, batch)
    jax.debug.callback(lambda m: seen.append(np.asarray(m)), mask)
    return mask

  sensor_dropout.sample_masks = spy
  try:
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))
    out = jax.jit(agent.update_camera_free)(state, _batch(5, batch=64, sensors=FREE), jax.random.PRNGKey(6))
    jax.block_until_ready(out)
  finally:
    sensor_dropout.sample_masks = real
  mask = np.asarray(seen[-1])
  assert mask.shape == (64, 3) and not mask[:, 2].any() and mask[:, :2].any(axis=1).all()
  assert mask[:, 0].any() and mask[:, 1].any() and (mask[:, 0] & mask[:, 1]).any()


def test_the_auxiliary_loss_runs_in_the_full_updates_only():
  agent = agents.make_agent(dataclasses.replace(CONFIG, aux_weight=0.5), ALL)
  state = jax.jit(agent.init)(jax.random.PRNGKey(0))
  _, free = jax.jit(agent.update_camera_free)(state, _batch(7, sensors=FREE), jax.random.PRNGKey(8))
  _, full = jax.jit(agent.update)(state, _batch(7, batch=16), jax.random.PRNGKey(8))
  assert float(free["aux_loss"]) == 0.0 and float(full["aux_loss"]) > 0.0


def test_no_camera_free_update_when_the_critic_sees_the_camera():
  assert agents.make_agent(dataclasses.replace(CONFIG, critic_sensors=None), ALL).update_camera_free is None
  with pytest.raises(ValueError, match="subset"):
    agents.make_agent(dataclasses.replace(CONFIG, critic_sensors=("camera",)), FREE)
  with pytest.raises(ValueError, match="critic_sensors"):
    agents.AgentConfig(algo="naf", critic_sensors=FREE).validate()


def test_camera_free_minibatch_is_the_full_one_without_the_frames():
  buffer = replay.init(32, 4, {s: x[0] for s, x in _obs(0, 1).items()})
  for t in range(10):
    obs = _obs(t, 4)
    step = replay.StepData(
      obs=obs,
      action=np.zeros((4, 2), np.float32),
      reward=np.full(4, t, np.float32),
      done=np.zeros(4, bool),
      truncation=np.zeros(4, bool),
      is_first=np.full(4, t == 0),
      discard=np.zeros(4, bool),
    )
    buffer = replay.insert(buffer, step)
  key = jax.random.PRNGKey(0)
  full = replay.stratified_sample(buffer, key, 8, 0.97, n_step=3)
  free = replay.stratified_sample(buffer, key, 8, 0.97, n_step=3, names=FREE)
  assert set(free.obs) == set(FREE) and set(free.next_obs) == set(FREE)
  for name in FREE:
    np.testing.assert_array_equal(free.obs[name], full.obs[name])
  np.testing.assert_array_equal(free.reward, full.reward)


def test_a_split_network_runs_each_sample_through_its_group_trunk():
  """split_on='camera': rows with the camera get the 'on' trunk, the others the 'off' one, each
  equal to an unsplit network holding that trunk; trunk needs the mask."""
  split = networks.make_network(ALL, 2, hidden=16, head_init_scale=1.0, split_on="camera")
  plain = networks.make_network(ALL, 2, hidden=16, head_init_scale=1.0)
  params, bn = split.init(jax.random.PRNGKey(0))
  assert set(params["off"]) == {"fc0", "fc1", "head"}
  on_params = {k: v for k, v in params.items() if k != "off"}
  off_params = {**on_params, **params["off"]}
  mask = np.asarray(sensor_dropout.sample_masks(jax.random.PRNGKey(1), sensor_dropout.config_probs(3), 32))
  assert mask[:, 2].any() and not mask[:, 2].all()
  obs = _obs(0, 32)
  out, _ = split.apply(params, bn, obs, mask, False)
  want_on, _ = plain.apply(on_params, bn, obs, mask, False)
  want_off, _ = plain.apply(off_params, bn, obs, mask, False)
  want = np.where(mask[:, 2:3], np.asarray(want_on), np.asarray(want_off))
  np.testing.assert_allclose(np.asarray(out), want, rtol=1e-6, atol=1e-6)
  assert not np.allclose(np.asarray(want_on), np.asarray(want_off))  # two different trunks
  with pytest.raises(ValueError, match="needs the mask"):
    split.trunk(params, np.zeros((1, sum(split.feature_widths)), np.float32))
  with pytest.raises(ValueError, match="split_on"):
    networks.make_network(FREE, 2, split_on="camera")


@pytest.mark.slow
def test_split_trunk_keeps_the_camera_trunk_out_of_the_camera_free_updates():
  config = dataclasses.replace(CONFIG, critic_sensors=None, free_critic=True, split_trunk=True)
  agent = agents.make_agent(config, ALL)
  state = jax.jit(agent.init)(jax.random.PRNGKey(1))
  free, _ = jax.jit(agent.update_camera_free)(state, _batch(2, sensors=FREE), jax.random.PRNGKey(3))
  changed = _changed(state.params["actor"], free.params["actor"])
  trunk = ("['fc0']", "['fc1']", "['head']", "['camera']")
  assert not any(v for k, v in changed.items() if k.startswith(trunk))  # the camera group's trunk untouched
  assert any(v for k, v in changed.items() if k.startswith("['off']"))
  assert any(v for k, v in changed.items() if k.startswith("['laser']"))
  full, _ = jax.jit(agent.update)(state, _batch(2, batch=16), jax.random.PRNGKey(4))
  changed = _changed(state.params["actor"], full.params["actor"])
  assert any(v for k, v in changed.items() if k.startswith("['fc0']"))
  # the sub-policies' outputs come from their own trunk: camera-less rows ignore the 'on' trunk
  no_camera = sensor_dropout.all_on(4, 3).at[:, 2].set(False)
  obs = _obs(5, 4)
  moved = dataclasses.replace(
    state, params={**state.params, "actor": {**state.params["actor"], "head": free.params["actor"]["off"]["head"]}}
  )
  np.testing.assert_array_equal(
    np.asarray(agent.act_batch(state, obs, no_camera)), np.asarray(agent.act_batch(moved, obs, no_camera))
  )


@pytest.mark.parametrize(
  "overrides, match",
  [
    (dict(camera_free_updates=2), "camera_free_updates"),  # critic sees the camera
    (dict(camera_free_updates=2, critic_sensors=FREE, sensors=FREE), "camera_free_updates"),  # no camera
    (dict(camera_free_updates=2, critic_sensors=FREE, sd_objective="all"), "camera_free_updates"),
    (dict(camera_free_updates=2, critic_sensors=FREE, camera_free_batch_size=0), "camera_free_batch_size"),
    (dict(critic_sensors=("camera",), sensors=FREE), "critic_sensors"),
    (dict(free_critic=True), "free_critic"),  # never trained without camera-free updates
    (dict(free_critic=True, camera_free_updates=2, sensors=FREE), "free_critic"),  # no camera
    (dict(free_critic=True, camera_free_updates=2, critic_sensors=FREE), "free_critic"),
    (dict(free_critic=True, camera_free_updates=2, algo="naf"), "free_critic"),
    (dict(split_trunk=True, sensors=FREE), "split_trunk"),  # no camera to split on
    (dict(split_trunk=True, algo="naf"), "split_trunk"),
    (dict(split_trunk=True, dropout="none"), "split_trunk"),
  ],
)
def test_train_config_checks_camera_free_updates(overrides, match):
  with pytest.raises(ValueError, match=match):
    presets.resolve("cpu-default", **overrides)


def test_camera_free_config_round_trips_through_config_json():
  config = presets.resolve("cpu-default", critic_sensors=FREE, camera_free_updates=4)
  again = config_lib.from_dict(config_lib.to_dict(config))
  assert again == config and again.agent.critic_sensors == FREE
  assert "critic_sensors" not in config_lib.to_dict(presets.resolve("cpu-default"))["agent"]
  config = presets.resolve("cpu-default", free_critic=True, camera_free_updates=4)
  assert config_lib.from_dict(config_lib.to_dict(config)) == config
  assert "free_critic" not in config_lib.to_dict(presets.resolve("cpu-default"))["agent"]
  config = presets.resolve("cpu-default", split_trunk=True)
  assert config_lib.from_dict(config_lib.to_dict(config)) == config
  assert "split_trunk" not in config_lib.to_dict(presets.resolve("cpu-default"))["agent"]


@pytest.mark.slow
@pytest.mark.parametrize("extra", [dict(), dict(critic_sensors=None, free_critic=True, split_trunk=True)])
def test_after_a_full_update_a_camera_free_update_still_leaves_the_camera_path_alone(extra):
  """Once a full update has given the camera path Adam moments, a camera-free update (zero gradient
  there) must not step it on its momentum, nor move its target networks toward it."""
  agent = agents.make_agent(dataclasses.replace(CONFIG, **extra), ALL)
  state = jax.jit(agent.init)(jax.random.PRNGKey(1))
  full, _ = jax.jit(agent.update)(state, _batch(2, batch=16), jax.random.PRNGKey(4))
  free, _ = jax.jit(agent.update_camera_free)(full, _batch(5, sensors=FREE), jax.random.PRNGKey(6))
  camera = ("['camera']",) + (("['fc0']", "['fc1']", "['head']") if extra else ())
  for tree in ("params", "target_params"):
    changed = _changed(getattr(full, tree)["actor"], getattr(free, tree)["actor"])
    assert not any(v for k, v in changed.items() if k.startswith(camera)), tree
    assert any(v for k, v in changed.items() if k.startswith("['laser']")), tree
  changed = _changed(full.opt_state["actor"], free.opt_state["actor"])
  assert not any(v for k, v in changed.items() if "['camera']" in k)  # its Adam moments kept as well
  # the fc0 weights that read the camera features get no gradient from a camera-free minibatch
  rows = slice(sum(agent.feature_widths[:2]), None)
  fc0 = "off" if extra else None
  w_full = (full.params["actor"][fc0] if fc0 else full.params["actor"])["fc0"]["w"][rows]
  w_free = (free.params["actor"][fc0] if fc0 else free.params["actor"])["fc0"]["w"][rows]
  np.testing.assert_array_equal(np.asarray(w_full), np.asarray(w_free))
  if extra:  # the camera critic, which only the full updates train, keeps its target too
    assert not any(_changed(full.target_params["critic"], free.target_params["critic"]).values())
