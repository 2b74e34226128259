"""Tests for mjx_racer.sim.env: shapes per sensor subset, jit/vmap/brax wrappers, no retracing,
determinism, reward terms, each termination, action sanitising, laps."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import BATCH, OVAL_EPISODE, TINY_OPTIONS, Poses, keys, place, unbatch, zeros_action
from mjx_racer import EnvConfigError, make_env, shipped_tracks
from mjx_racer.sim.track import load_track

REQUIRED_METRICS = (
  "reward/progress",
  "reward/side_drift",
  "reward/off_center",
  "progress",
  "laps",
  "lap_time",
  "bad_actions",
  "off_track",
  "backwards",
  "stalled",
  "nonfinite",
)
FLAGS = ("off_track", "backwards", "stalled", "nonfinite")


def _expected_obs(env, sensors):
  n = env.config.image_size
  full = {"physical": ((10,), jnp.float32), "laser": ((4, 19), jnp.float32), "camera": ((4, n, n, 3), jnp.uint8)}
  return {k: full[k] for k in sensors}


def _check_obs(obs, expected, batch=()):
  assert set(obs) == set(expected), f"obs keys {sorted(obs)} != selected sensors {sorted(expected)}"
  for k, (shape, dtype) in expected.items():
    assert obs[k].shape == batch + shape, f"{k}: shape {obs[k].shape}, expected {batch + shape}"
    assert obs[k].dtype == dtype, f"{k}: dtype {obs[k].dtype}, expected {dtype}"


def _poses(n, **fields):
  """n poses at centerline sample 20 of tiny (a straight), overridden per field with arrays."""
  base = dict(index=np.full(n, 20), lateral=np.zeros(n), yaw_error=np.zeros(n), speed=np.zeros(n))
  base.update({k: np.asarray(v, np.float64) if k != "index" else np.asarray(v) for k, v in fields.items()})
  return Poses(**base)


def _set_fields(state, **arrays):
  """Replaces RacerState fields (e.g. steps, stalled) per batch entry, keeping dtypes."""
  rs = state.pipeline_state
  new = {k: jnp.asarray(v, getattr(rs, k).dtype) for k, v in arrays.items()}
  return state.replace(pipeline_state=dataclasses.replace(rs, **new))


# --- shapes, dtypes, compilation ---------------------------------------------------------------


@pytest.mark.parametrize("sensors", [("physical",), ("laser",), ("camera", "physical")])
def test_only_selected_sensors_with_their_shapes(sensors):
  env = make_env("tiny", sensors=sensors)
  assert set(env.observation_size) == set(sensors)
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
  _check_obs(state.obs, _expected_obs(env, sensors))
  nxt = jax.eval_shape(env.step, state, jnp.zeros(2))
  _check_obs(nxt.obs, _expected_obs(env, sensors))
  assert jax.tree.structure(nxt) == jax.tree.structure(state), "step must return the pytree reset returns"


@pytest.mark.parametrize("name", [t for t in shipped_tracks() if t != "tiny"])  # tiny: compiled below
def test_every_shipped_track_traces_with_all_sensors(name):
  env = make_env(name)
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
  nxt = jax.eval_shape(env.step, state, jnp.zeros(2))
  _check_obs(nxt.obs, _expected_obs(env, ("physical", "laser", "camera")))


def test_jit_vmap_all_sensors_shapes_and_finite(tiny, tiny_reset_state):
  env = tiny.env
  state = tiny_reset_state
  _check_obs(state.obs, _expected_obs(env, env.sensors), batch=(BATCH,))
  actions = jnp.tile(jnp.array([0.2, 1.0], jnp.float32), (BATCH, 1))
  for _ in range(3):
    state = tiny.step(state, actions)
  _check_obs(state.obs, _expected_obs(env, env.sensors), batch=(BATCH,))
  for k in ("physical", "laser"):
    assert np.all(np.isfinite(np.asarray(state.obs[k]))), k
  assert state.reward.shape == state.done.shape == (BATCH,)
  assert state.reward.dtype == state.done.dtype == jnp.float32
  assert np.all(np.asarray(state.done) == 0)
  assert set(REQUIRED_METRICS) <= set(state.metrics)
  assert set(state.metrics) == set(tiny_reset_state.metrics)
  assert "truncation" in state.info
  assert env.dt == pytest.approx(env.config.timestep * env.config.substeps)


def test_second_call_does_not_retrace(tiny, tiny_reset_state, oval):
  state = tiny.step(tiny_reset_state, zeros_action())
  before = dict(tiny.traces)
  assert before["step"] >= 1 and before["reset"] >= 1
  tiny.reset(keys(11))
  state = tiny.step(state, jnp.full((BATCH, 2), 0.3, jnp.float32))  # step's own output, new values
  tiny.step(place(state, tiny.env, _poses(2, speed=[3.0, 4.0])), zeros_action())
  assert tiny.traces == before, f"retraced: {before} -> {tiny.traces}"
  o = oval.step(oval.reset(keys(12)), zeros_action())
  before = dict(oval.traces)
  oval.step(oval.step(o, jnp.ones((BATCH, 2), jnp.float32)), zeros_action())
  oval.reset(keys(13))
  assert oval.traces == before, f"retraced: {before} -> {oval.traces}"


# --- determinism and brax wrappers (oval: random starts, EpisodeWrapper, VmapWrapper, AutoReset) ---


def _rollout(oval, seed, n):
  state = oval.reset(keys(seed))
  actions = jax.random.uniform(jax.random.PRNGKey(seed + 1000), (n, BATCH, 2), minval=-1.0, maxval=1.0)
  out = []
  for a in actions:
    state = oval.step(state, a)
    out.append(state)
  return out


def test_same_seed_same_trajectory_other_seed_differs(oval):
  a, b, c = _rollout(oval, 5, 2), _rollout(oval, 5, 2), _rollout(oval, 6, 2)
  for x, y in zip(a, b):
    for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y)):
      np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
  qa, qc = np.asarray(a[0].pipeline_state.data.qpos[:, :2]), np.asarray(c[0].pipeline_state.data.qpos[:, :2])
  assert np.linalg.norm(qa - qc, axis=-1).min() > 1.0, "random_start: other seeds must start elsewhere"
  qa = np.asarray(a[0].pipeline_state.data.qpos[:, :2])
  assert len(np.unique(np.round(qa))) > BATCH // 2, "random_start: the batch's keys must start apart"


def test_start_speed_range_draws_each_reset_speed_inside_it():
  env = make_env("tiny", sensors=("physical",), random_start=True, start_speed=3.0, start_speed_max=12.0)
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
  qvel = np.asarray(state.pipeline_state.data.qvel)
  speed = np.linalg.norm(qvel[:, :2], axis=-1)
  assert speed.min() >= 3.0 - 1e-4 and speed.max() <= 12.0 + 1e-4, (speed.min(), speed.max())
  assert speed.max() - speed.min() > 6.0, f"64 resets should spread over [3, 12] m/s, got {speed}"
  np.testing.assert_allclose(np.asarray(state.obs["physical"][:, 0]), speed, atol=1e-3)  # the car-frame speed
  fixed = jax.jit(jax.vmap(make_env("tiny", sensors=("physical",), start_speed=3.0).reset))(keys(0))
  np.testing.assert_allclose(np.linalg.norm(np.asarray(fixed.pipeline_state.data.qvel)[:, :2], axis=-1), 3.0, rtol=1e-5)


def test_brax_episode_and_auto_reset_wrappers(oval):
  state = oval.reset(keys(21))
  first_qpos = np.asarray(state.pipeline_state.data.qpos)
  go = jnp.tile(jnp.array([0.0, 1.0], jnp.float32), (BATCH, 1))
  for t in range(1, OVAL_EPISODE + 2):
    state = oval.step(state, go)
    done = np.asarray(state.done)
    if t < OVAL_EPISODE:
      assert np.all(done == 0), f"done at step {t}"
      assert np.abs(np.asarray(state.pipeline_state.data.qpos) - first_qpos).max() > 1e-3
    elif t == OVAL_EPISODE:
      assert np.all(done == 1) and np.all(np.asarray(state.info["truncation"]) == 1)
      # auto-reset: back at the start, observation from the reset
      np.testing.assert_array_equal(np.asarray(state.pipeline_state.data.qpos), first_qpos)
      np.testing.assert_array_equal(np.asarray(state.obs["laser"]), np.asarray(state.info["first_obs"]["laser"]))
      assert np.all(np.asarray(state.pipeline_state.steps) == 0)
    else:
      assert np.all(done == 0) and np.all(np.asarray(state.pipeline_state.steps) == 1)
  assert state.obs["laser"].shape == (BATCH, 4, 19)


# --- reward ---------------------------------------------------------------------------------


def test_forward_along_centerline_beats_drift_and_off_center(tiny, tiny_reset_state):
  v = 10.0
  poses = _poses(
    5, yaw_error=np.radians([0.0, 30.0, -30.0, 0.0, 0.0]), lateral=[0.0, 0.0, 0.0, 3.0, 0.0], speed=[v, v, v, v, 0.0]
  )
  state = tiny.step(place(tiny_reset_state, tiny.env, poses), zeros_action())
  r = np.asarray(state.reward)[:5]
  m = {k: np.asarray(x)[:5] for k, x in state.metrics.items()}
  aligned, drift_l, drift_r, off_center, still = range(5)
  assert 0.7 * v < r[aligned] <= 1.05 * v
  assert m["progress"][aligned] == pytest.approx(r[aligned] * tiny.env.dt, rel=0.2)
  assert abs(m["reward/side_drift"][aligned]) < 0.05 * v and abs(m["reward/off_center"][aligned]) < 0.05 * v
  for i in (drift_l, drift_r):
    assert m["reward/side_drift"][i] < -0.3 * v, "heading 30 deg off the track must pay the side-drift term"
    assert r[i] < r[aligned] - 0.3 * v
  assert r[drift_l] == pytest.approx(r[drift_r], abs=0.05 * v)
  assert m["reward/off_center"][off_center] < -0.4 * v and r[off_center] < r[aligned] - 0.4 * v
  assert abs(r[still]) < 0.5
  total = sum(m[f"reward/{k}"] for k in ("progress", "side_drift", "off_center"))
  np.testing.assert_allclose(total, r, atol=1e-4)
  assert np.all(np.asarray(state.done)[:5] == 0)


def test_throttle_from_rest_earns_reward_and_progress(tiny, tiny_reset_state):
  state, total = tiny_reset_state, np.zeros(BATCH)
  go = jnp.tile(jnp.array([0.0, 1.0], jnp.float32), (BATCH, 1))
  for _ in range(20):
    state = tiny.step(state, go)
    total += np.asarray(state.reward)
  assert np.all(total > 5.0)
  assert np.all(np.asarray(state.metrics["progress"]) > 2.0)
  assert np.all(np.asarray(state.done) == 0)


def test_completing_a_lap_counts_it(tiny, tiny_reset_state):
  env = tiny.env
  n = len(env.track.s)
  state = place(tiny_reset_state, env, _poses(2, index=[n - 1, 20], speed=[10.0, 10.0]))
  length = env.track.length  # the step drives ~1 m: entry 0 completes its lap, entry 1 does not
  state = _set_fields(
    state,
    progress=np.r_[length - 0.3, length - 3.0, np.zeros(BATCH - 2)],
    steps=np.full(BATCH, 400),
    lap_start=np.full(BATCH, 0.0),
  )
  state = tiny.step(state, zeros_action())
  laps, lap_time = np.asarray(state.metrics["laps"]), np.asarray(state.metrics["lap_time"])
  assert laps[0] == 1 and laps[1] == 0
  assert lap_time[0] == pytest.approx(401 * env.dt, rel=1e-4) and lap_time[1] == 0


# --- termination ----------------------------------------------------------------------------


def test_each_termination_fires(tiny, tiny_reset_state):
  env = tiny.env
  assert (env.config.max_steps, env.config.stall_steps) == (TINY_OPTIONS["max_steps"], TINY_OPTIONS["stall_steps"])
  half = 0.5 * env.track.width
  cases = ["ok", "off_track", "backwards", "stalled", "slow_not_yet", "nonfinite", "truncation"]
  poses = _poses(
    len(cases),
    speed=[5.0, 5.0, 5.0, 0.0, 0.0, 5.0, 5.0],
    lateral=[0.0, 1.3 * half, 0.0, 0.0, 0.0, 0.0, 0.0],
    yaw_error=[0.0, 0.0, np.pi, 0.0, 0.0, 0.0, 0.0],
  )
  state = place(tiny_reset_state, env, poses)
  steps = np.full(BATCH, 10)
  stalled = np.zeros(BATCH)
  steps[[3, 4]] = env.config.stall_steps + 10
  stalled[3] = env.config.stall_steps - 1  # one more stalled step ends it
  steps[6] = env.config.max_steps - 1
  state = _set_fields(state, steps=steps, stalled=stalled)
  rs = state.pipeline_state
  qvel = rs.data.qvel.at[5, 0].set(jnp.nan)
  state = state.replace(pipeline_state=dataclasses.replace(rs, data=rs.data.replace(qvel=qvel)))

  out = tiny.step(state, zeros_action())
  got = {k: np.asarray(out.metrics[k]) for k in FLAGS}
  done, trunc = np.asarray(out.done), np.asarray(out.info["truncation"])
  for i, case in enumerate(cases):
    if case == "nonfinite":
      assert got["nonfinite"][i] == 1 and done[i] == 1 and trunc[i] == 0
      assert np.asarray(out.reward)[i] == 0.0
      assert all(np.asarray(out.metrics[f"reward/{k}"])[i] == 0.0 for k in ("progress", "side_drift", "off_center"))
      continue
    expected = {k: float(k == case) for k in FLAGS}
    assert {k: float(got[k][i]) for k in FLAGS} == expected, case
    assert done[i] == float(case in FLAGS or case == "truncation"), case
    assert trunc[i] == float(case == "truncation"), case
  assert np.all(np.isfinite(np.asarray(out.reward)))


# --- actions --------------------------------------------------------------------------------


def test_nonfinite_actions_zeroed_and_counted_out_of_range_clipped(tiny, tiny_reset_state):
  nan, inf = np.nan, np.inf
  actions = np.array(
    [
      [0.3, 0.5],
      [0.3, nan],
      [0.3, 0.0],  # 1 == 2
      [nan, 0.5],
      [0.0, 0.5],  # 3 == 4
      [inf, -inf],
      [0.0, 0.0],  # 5 == 6
      [5.0, 3.0],
      [1.0, 1.0],  # 7 == 8
      [-7.0, -2.0],
      [-1.0, -1.0],  # 9 == 10
    ]
    + [[0.0, 0.0]] * (BATCH - 11),
    np.float32,
  )
  state = place(tiny_reset_state, tiny.env, _poses(BATCH, speed=np.full(BATCH, 5.0)))
  out = tiny.step(state, jnp.asarray(actions))
  qpos = np.asarray(out.pipeline_state.data.qpos)
  assert np.all(np.isfinite(qpos))
  for a, b in ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10)):
    np.testing.assert_allclose(qpos[a], qpos[b], atol=1e-6, err_msg=f"actions {actions[a]} vs {actions[b]}")
  for a, b in ((0, 2), (8, 0), (10, 6)):  # the action has an effect, so the equalities above mean something
    assert np.abs(qpos[a] - qpos[b]).max() > 1e-4
  bad = np.asarray(out.metrics["bad_actions"])
  np.testing.assert_array_equal(bad[:11], [0, 1, 0, 1, 0, 1, 0, 0, 0, 0, 0])
  again = tiny.step(out, jnp.asarray(actions))
  np.testing.assert_array_equal(np.asarray(again.metrics["bad_actions"])[:11], [0, 2, 0, 2, 0, 2, 0, 0, 0, 0, 0])


# --- host side ------------------------------------------------------------------------------


def test_to_mujoco_gives_the_full_scene_at_the_state(tiny, tiny_reset_state):
  import mujoco

  state = tiny.step(place(tiny_reset_state, tiny.env, _poses(1, yaw_error=[0.4], speed=[6.0])), zeros_action())
  one = unbatch(state, 0)
  m, d = tiny.env.to_mujoco(one)
  np.testing.assert_allclose(d.qpos, np.asarray(one.pipeline_state.data.qpos), atol=1e-6)
  np.testing.assert_allclose(d.qvel, np.asarray(one.pipeline_state.data.qvel), atol=1e-6)
  car = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")
  np.testing.assert_allclose(d.xpos[car][:2], np.asarray(one.pipeline_state.data.qpos[:2]), atol=1e-5)
  assert m.ngeom > tiny.env.scene.physics.ngeom  # the full scene, walls included
  with pytest.raises(ValueError):
    tiny.env.to_mujoco(state)  # batched


def test_bad_options_and_sensor_sets_raise():
  for kwargs in (
    dict(sensors=()),
    dict(sensors=("sonar",)),
    dict(sensors=("laser", "laser")),
    dict(bogus_option=1),
    dict(substeps=0),
    dict(max_steps=0),
    dict(lidar_range=-1.0),
    dict(image_size=3),
    dict(start_speed=5.0, start_speed_max=4.0),
    dict(start_speed_max=81.0),
  ):
    with pytest.raises(EnvConfigError):
      make_env("tiny", **kwargs)


def test_envs_of_one_track_and_sensor_geometry_share_their_static_parts():
  """A run builds its training and evaluation envs of one track: they share the culling tables,
  the scene and the MJX model, which take seconds to build; another track, lidar range or
  image size builds its own."""
  train = make_env("tiny", **TINY_OPTIONS)
  evaluation = make_env("tiny", max_steps=100, random_start=True, start_speed_max=10.0)
  for part in ("scene", "_model", "_lidar", "_camera", "_physics_step", "_project"):
    assert getattr(train, part) is getattr(evaluation, part), part
  short = make_env("tiny", lidar_range=5.0)
  small = make_env("tiny", image_size=16)
  assert short._lidar is not train._lidar and small._camera is not train._camera
  ranges = np.asarray(jax.jit(short.reset)(jax.random.PRNGKey(0)).obs["laser"])
  assert ranges.max() <= 5.0 < np.asarray(jax.jit(train.reset)(jax.random.PRNGKey(0)).obs["laser"]).max()
  assert small.observation_size["camera"][-3:-1] == (16, 16)
  track = load_track("tiny")
  wider = dataclasses.replace(track, width=track.width + 1.0)  # the same name, another track
  assert make_env(wider).scene is not train.scene and make_env(track).scene is train.scene
  assert make_env("tiny", ("physical",))._lidar is None


def test_nonfinite_physics_leaves_no_nan_in_obs_or_metrics(tiny, tiny_reset_state):
  """A blown-up simulation ends the episode, but must not leak NaN: brax's EpisodeWrapper sums
  metrics into episode_metrics and clears them with `*= 1 - done`, so one NaN stays forever."""
  rs = tiny_reset_state.pipeline_state
  qvel = rs.data.qvel.at[0, 0].set(jnp.nan)
  state = tiny_reset_state.replace(pipeline_state=dataclasses.replace(rs, data=rs.data.replace(qvel=qvel)))
  out = tiny.step(state, zeros_action())
  assert np.asarray(out.metrics["nonfinite"])[0] == 1 and np.asarray(out.done)[0] == 1
  bad_metrics = [k for k, v in out.metrics.items() if not np.isfinite(np.asarray(v)[0])]
  bad_obs = [k for k, v in out.obs.items() if not np.all(np.isfinite(np.asarray(v)[0]))]
  assert not bad_metrics and not bad_obs, f"NaN in metrics {bad_metrics} and obs {bad_obs}"


def test_physical_sensor_matches_mujoco(tiny, tiny_reset_state):
  """[car-frame velocity (3), trackPos, heading error, 4 wheel spins, motor] from to_mujoco's MjData."""
  import mujoco

  from conftest import random_poses
  from mjx_racer.sim.track import make_projector

  env = tiny.env
  poses = random_poses(env.track, BATCH, seed=42, speed=8.0)
  state = tiny.step(place(tiny_reset_state, env, poses), jnp.tile(jnp.array([0.3, 0.5], jnp.float32), (BATCH, 1)))
  project = jax.jit(make_projector(env.track))
  for b in range(4):
    m, d = env.to_mujoco(unbatch(state, b))
    car = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")
    rot = d.xmat[car].reshape(3, 3)
    velocity = np.zeros(6)  # [angular, linear] at the car frame's origin, in the car frame
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, car, velocity, 1)
    v = velocity[3:]
    _, lateral, tangent = (float(x) for x in project(jnp.asarray(d.qpos[:2], jnp.float32))[:3])
    yaw = np.arctan2(rot[1, 0], rot[0, 0])
    theta = (yaw - tangent + np.pi) % (2 * np.pi) - np.pi
    spin = [
      d.qvel[m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"spin_{w}")]]
      for w in ("fl", "fr", "rl", "rr")
    ]
    ref = np.r_[v, lateral / (0.5 * env.track.width), theta, spin, np.mean(spin[2:])]
    np.testing.assert_allclose(np.asarray(state.obs["physical"][b]), ref, atol=2e-3, rtol=1e-4)
  assert np.abs(np.asarray(state.obs["physical"])[:4, 0]).min() > 3.0  # moving: the check is not vacuous


@pytest.mark.slow
def test_moving_reset_stacks_show_the_car_moving():
  # At a moving start the stacks hold the frames of the last control steps along the start
  # velocity: their frame-to-frame change matches what the car sees once it has really driven.
  options = dict(sensors=("laser", "camera"), start_speed=12.0, image_size=16)
  env = make_env("tiny", **options)
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  state = reset(jax.random.PRNGKey(0))
  ring = np.asarray(state.obs["laser"])
  for k in range(1, 4):  # row k: sensed at the pose k steps back
    qpos = state.pipeline_state.data.qpos.at[:2].add(-k * env.dt * state.pipeline_state.data.qvel[:2])
    laser, frame = env._sense(qpos, env._project(qpos[:2])[0])
    np.testing.assert_allclose(ring[k], np.asarray(laser), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(state.obs["camera"][k]), np.asarray(frame))
  change_at_reset = np.abs(np.diff(ring, axis=0)).mean()
  for _ in range(3):  # coast: the speed stays about 12 m/s
    state = step(state, jnp.zeros(2))
  change_driven = np.abs(np.diff(np.asarray(state.obs["laser"]), axis=0)).mean()
  assert change_at_reset > 0.1 and change_at_reset == pytest.approx(change_driven, rel=0.25)
  assert not np.array_equal(np.asarray(state.obs["camera"][0]), np.asarray(state.obs["camera"][3]))
  for standing in (
    make_env("tiny", **dict(options, start_speed=0.0)),
    make_env("tiny", **options, start_history=False),
  ):
    still = jax.jit(standing.reset)(jax.random.PRNGKey(0)).obs
    for name in ("laser", "camera"):
      assert np.all(np.asarray(still[name]) == np.asarray(still[name][:1])), name


# --- driving the circuit backwards ------------------------------------------------------------


def _backwards_json(name: str) -> dict:
  """The track whose control points run the other way: its own spline, the same curve."""
  from mjx_racer.sim.track import load_track

  data = load_track(name).to_json()
  return dict(data, name=f"{name}-backwards", points=data["points"][::-1])


def test_a_reversed_episode_senses_and_scores_as_the_reversed_circuit():
  """reverse_prob=1 drives the circuit backwards: from the same car states, the physical sensor,
  the laser, the reward and the progress equal those of the circuit whose control points run the
  other way, an independently built centerline."""
  from mjx_racer.sim.track import make_projector

  sensors = ("physical", "laser")
  backwards = make_env("tiny", sensors, random_start=True, reverse_prob=1.0)
  reference = make_env(_backwards_json("tiny"), sensors, random_start=True)
  ks = keys(3)
  a = jax.jit(jax.vmap(backwards.reset))(ks)
  b = jax.jit(jax.vmap(reference.reset))(ks)
  a_start = a
  s, _, _, index = jax.vmap(make_projector(reference.track))(a.pipeline_state.data.qpos[:, :2])
  b = b.replace(
    pipeline_state=dataclasses.replace(b.pipeline_state, data=a.pipeline_state.data, s=s, track_index=index)
  )
  np.testing.assert_allclose(np.asarray(a.obs["physical"][:, 4]), 0.0, atol=1e-4)  # turned around: no heading error
  action = jnp.tile(jnp.array([0.05, 0.6]), (BATCH, 1))
  step_a, step_b = jax.jit(jax.vmap(backwards.step)), jax.jit(jax.vmap(reference.step))
  for _ in range(6):  # the laser stacks are whole new frames after 4 steps
    a, b = step_a(a, action), step_b(b, action)
  np.testing.assert_allclose(np.asarray(a.obs["physical"]), np.asarray(b.obs["physical"]), atol=2e-3)
  np.testing.assert_allclose(np.asarray(a.obs["laser"]), np.asarray(b.obs["laser"]), atol=0.05)
  np.testing.assert_allclose(np.asarray(a.reward), np.asarray(b.reward), rtol=1e-2, atol=1e-3)
  progress = np.asarray(a.metrics["progress"])
  np.testing.assert_allclose(progress, np.asarray(b.metrics["progress"]), atol=0.02)
  assert progress.min() > 0.2, f"driving backwards must count as progress, got {progress}"
  forward = jax.jit(jax.vmap(make_env("tiny", ("physical",), random_start=True).reset))(ks)
  np.testing.assert_array_equal(  # the same seeded start points: only the heading turns
    np.asarray(forward.pipeline_state.data.qpos[:, :2]), np.asarray(a_start.pipeline_state.data.qpos[:, :2])
  )


def test_reverse_prob_draws_both_directions_and_evaluations_drive_forwards():
  from mjx_racer.training import config as config_lib

  env = make_env("tiny", ("physical",), random_start=True, reverse_prob=0.5)
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
  direction = np.asarray(state.pipeline_state.direction)
  assert set(direction) == {-1.0, 1.0} and 16 < (direction < 0).sum() < 48, direction
  np.testing.assert_allclose(np.asarray(state.obs["physical"][:, 4]), 0.0, atol=1e-4)
  stepped = jax.jit(jax.vmap(env.step))(state, jnp.tile(jnp.array([0.0, 1.0]), (64, 1)))
  assert np.asarray(stepped.reward).min() > 0, "full throttle along either direction earns reward"
  with pytest.raises(EnvConfigError, match="reverse_prob"):
    make_env("tiny", ("physical",), reverse_prob=1.5)
  with pytest.raises(ValueError, match="reverse_prob"):
    config_lib.TrainConfig(track="tiny", reverse_prob=-0.1).validate()
  config = config_lib.TrainConfig(track="tiny", reverse_prob=0.5)
  assert config_lib.env_options(config)["reverse_prob"] == 0.5
  assert config_lib.eval_env_options(config)["reverse_prob"] == 0.0
