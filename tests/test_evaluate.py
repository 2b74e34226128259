"""Tests for mjx_racer.evaluation.sweep (`mjx-racer eval`) and mjx_racer.evaluation.render (`mjx-racer render`).

One tiny physical+laser run (2 seeds) is trained per module. Every sweep below has
the same shapes (2 seeds x 12 episodes of 15 steps), so the sweep compiles once.
"""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from conftest import train_run
from mjx_racer import cli
from mjx_racer.training import config as config_lib, presets
from mjx_racer.evaluation import sweep as ev, render
from mjx_racer.evaluation.policy import load_policy, run_env
from mjx_racer.learn import sensor_dropout
from mjx_racer.sim.track import load_track

TRACK = load_track("tiny").to_json()
RUN = dataclasses.replace(
  presets.SMOKE,
  seeds=2,
  num_envs=2,
  chunk_steps=10,
  steps=40,
  max_steps=20,
  eval_max_steps=20,
  warmup_steps=20,
  buffer_capacity=40,
  updates_per_step=1,
  log_every=20,
  eval_every=0,
  checkpoint_every=40,
  batch_size=4,
  agent=dataclasses.replace(presets.SMOKE.agent, head_init_scale=1.0),
)
STEPS = 15
NOISE = (0.0, "laser=0.5")
SUBSETS = ["physical", "laser", "physical+laser"]  # sensor_dropout's table order


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  return train_run(tmp_path_factory, RUN, TRACK, "eval_run")


@pytest.fixture(scope="module")
def policies(run_dir):
  return [load_policy(run_dir, s) for s in range(RUN.seeds)]


def _sweep(policies, failures="all-subsets", key=0, episodes=2, noise=NOISE):
  return ev.evaluate(
    policies, episodes=episodes, noise=noise, failures=failures, key=key, max_steps=STEPS, log=lambda msg: None
  )


@pytest.fixture(scope="module")
def swept(policies):
  return _sweep(policies)


@pytest.mark.slow
def test_result_structure_and_subset_names(swept):
  assert swept["sensors"] == ["physical", "laser"] and swept["seeds"] == [0, 1]
  assert list(swept["noise"]) == ["0", "laser=0.5"]
  assert swept["noise"]["laser=0.5"] == {"physical": 0.0, "laser": 0.5}
  table = swept["tracks"]["tiny"]
  assert list(table) == ["0", "laser=0.5"]
  for cells in table.values():
    assert list(cells) == SUBSETS
    for cell in cells.values():
      assert cell["episodes"] == 4  # 2 seeds x 2 episodes
      assert 0.0 <= cell["off_track"] <= 1.0
      for k in ("score", "laps", "progress", "steps"):
        raw = np.asarray(cell["raw"][k], np.float64)
        assert raw.shape == (2, 2) and np.all(np.isfinite(raw))
        assert cell[k]["mean"] == pytest.approx(raw.mean(), rel=1e-5, abs=1e-5)
        assert cell[k]["std"] == pytest.approx(raw.std(), rel=1e-4, abs=1e-5)
      assert np.all(np.asarray(cell["raw"]["steps"]) <= STEPS)
      done_early = np.asarray(cell["raw"]["steps"]) < STEPS  # off track is one way to end early
      assert np.all(done_early[np.asarray(cell["raw"]["off_track"]) > 0])
  assert swept["timing"]["tiny"]["episodes"] == 24
  assert "physical+laser" in ev.format_table(swept)


@pytest.mark.slow
def test_same_key_same_numbers_other_key_differs(policies, swept):
  assert _sweep(policies)["tracks"] == swept["tracks"]
  assert _sweep(policies, key=1)["tracks"] != swept["tracks"]
  scores = np.asarray(swept["tracks"]["tiny"]["0"]["physical+laser"]["raw"]["score"])
  assert not np.allclose(scores[0], scores[1])  # the two seeds are different policies (or starts)


@pytest.mark.slow
def test_failed_sensor_reads_zeros_and_changes_the_episode(swept):
  obs = {"physical": np.arange(1.0, 11.0, dtype=np.float32), "laser": np.full((4, 19), 7.0, np.float32)}
  sensors, key, quiet = ("physical", "laser"), jax.random.PRNGKey(3), np.zeros(2, np.float32)
  failed = ev.policy_obs(key, obs, sensors, np.array([True, False]), np.array([0.0, 0.5], np.float32))
  assert not np.any(failed["laser"])
  np.testing.assert_array_equal(failed["physical"], obs["physical"])
  noisy = ev.policy_obs(key, obs, sensors, np.array([True, True]), np.array([0.0, 0.5], np.float32))
  assert 0.3 < np.std(noisy["laser"] - obs["laser"]) < 0.7
  np.testing.assert_array_equal(ev.policy_obs(key, obs, sensors, np.array([True, True]), quiet)["laser"], obs["laser"])
  only_laser = ev.policy_obs(
    key, obs, sensors, np.array([True, True]), np.array([0.0, 0.5], np.float32), noisy=("laser",)
  )
  np.testing.assert_array_equal(only_laser["laser"], noisy["laser"])  # a sensor's noise ignores the others'
  cells = swept["tracks"]["tiny"]
  assert cells["0"]["physical"]["raw"]["score"] != cells["0"]["physical+laser"]["raw"]["score"]
  # laser noise changes every episode that sees the laser, and none that has it failed
  assert cells["laser=0.5"]["physical"]["raw"] == cells["0"]["physical"]["raw"]
  assert cells["laser=0.5"]["laser"]["raw"]["score"] != cells["0"]["laser"]["raw"]["score"]


@pytest.mark.slow
def test_random_failures_match_the_fixed_subset_episodes(policies, swept):
  # 6 episodes x 1 configuration: the same batch shape as the all-subsets sweep (one compile)
  rand = _sweep(policies, failures="random", episodes=6)
  cells = rand["tracks"]["tiny"]["0"]
  assert list(cells) == ["random"]
  drawn = cells["random"]["raw"]["subset"]
  assert len(drawn) == 2 and all(len(d) == 6 and set(d) <= set(SUBSETS) for d in drawn)
  assert len(set(drawn[0])) >= 2
  fixed = swept["tracks"]["tiny"]["0"]
  for seed in range(2):
    for e in range(2):  # episode e has the same key in both sweeps
      name = drawn[seed][e]
      assert cells["random"]["raw"]["score"][seed][e] == pytest.approx(fixed[name]["raw"]["score"][seed][e], rel=1e-5)


@pytest.mark.slow
def test_sweeps_start_standing_whatever_start_speeds_the_run_trained_with(policies):
  trained = dataclasses.replace(policies[0].config, start_speed_max=20.0)  # training drew 0-20 m/s
  policy = dataclasses.replace(policies[0], config=trained, make_env=functools.partial(run_env, trained, TRACK))
  assert policy.make_env().config.start_speed_max == 20.0
  keys = jax.random.split(jax.random.PRNGKey(0), 6)
  for start in ev.STARTS:
    env = ev.eval_env(policy, None, STEPS, start)
    assert env.config.max_steps == STEPS and env.config.random_start == (start == "random")
    assert env.config.start_speed == env.config.start_speed_max == 0.0
  env = ev.eval_env(policy, None, STEPS, "random")
  speed = jax.vmap(env.reset)(keys).obs["physical"][:, 0]  # forward speed at 6 random starts, m/s
  np.testing.assert_array_equal(speed, 0.0)


@pytest.mark.slow
def test_a_host_policy_drives_the_sweeps_episodes(policies, swept):
  policy, full = policies[0], np.ones(2, bool)
  act = jax.jit(jax.vmap(policy.act, in_axes=(0, None)))
  batches = []

  def predict(obs):  # a NumPy-in, NumPy-out policy, as SB3's predict is
    batches.append({k: v.shape for k, v in obs.items()})
    return np.asarray(act(obs, full))

  options = config_lib.env_options(RUN)
  host = ev.evaluate_host(
    predict, ("laser", "physical"), [TRACK], 2, NOISE, "all-subsets", 0, STEPS, log=lambda m: None, env_options=options
  )
  assert host["sensors"] == SUBSETS[-1].split("+") and host["seeds"] == [0] and list(host["tracks"]) == ["tiny"]
  assert len(batches) == STEPS and all(b == {"physical": (12, 10), "laser": (12, 4, 19)} for b in batches)
  for label in ("0", "laser=0.5"):  # with every sensor the unmasked host policy is the run's seed 0
    mine, theirs = (
      host["tracks"]["tiny"][label]["physical+laser"]["raw"],
      swept["tracks"]["tiny"][label]["physical+laser"]["raw"],
    )
    for k in ("laps", "progress", "off_track", "steps"):
      np.testing.assert_allclose(mine[k][0], theirs[k][0], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(mine["score"][0], theirs["score"][0], rtol=1e-4)
  with pytest.raises(ValueError, match="episodes"):
    ev.evaluate_host(predict, ("physical",), [TRACK], episodes=0)


@pytest.mark.slow
def test_bad_input(policies, run_dir, tmp_path, capsys):
  cases = [
    (dict(episodes=0), "episodes"),
    (dict(failures="some"), "failures"),
    (dict(noise=("camera=1",)), "camera"),
    (dict(noise=(-1.0,)), ">= 0"),
    (dict(noise=(0, 0.0)), "distinct"),
    (dict(tracks=("no_such_track",)), "no_such_track"),
    (dict(max_steps=0), "max_steps"),
  ]
  for kwargs, match in cases:
    with pytest.raises(ValueError, match=match):
      ev.evaluate(policies, **{"max_steps": STEPS, "log": lambda m: None, **kwargs})
  assert cli.main(["eval", str(tmp_path / "no_run")]) == 2
  assert cli.main(["eval", run_dir, "--seeds", "7"]) == 2
  assert cli.main(["render", run_dir, "--out", str(tmp_path / "x.avi")]) == 2
  assert cli.main(["render", run_dir, "--sensors", "camera", "--out", str(tmp_path / "x.gif")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 4 and all(line.startswith("mjx-racer: error: ") for line in err), err
  assert "config.json" in err[0] and "seed" in err[1] and ".gif" in err[2] and "camera" in err[3]


@pytest.mark.slow
def test_cli_eval_writes_the_same_json(run_dir, swept, tmp_path, capsys):
  out = tmp_path / "eval.json"
  args = [
    "eval",
    run_dir,
    "--episodes",
    "2",
    "--noise",
    "0",
    "laser=0.5",
    "--max-steps",
    str(STEPS),
    "--json",
    str(out),
  ]
  assert cli.main(args) == 0
  printed = capsys.readouterr().out
  assert all(name in printed for name in SUBSETS)
  with open(out) as f:
    written = json.load(f)
  assert written["tracks"] == json.loads(json.dumps(swept["tracks"]))
  assert written["run"] == run_dir and written["failures"] == "all-subsets"


# --- render ---------------------------------------------------------------------------
def test_lidar_panel_draws_beams_only_for_a_working_laser():
  beam = lambda img: np.all(np.asarray(img) == render.BEAM, axis=-1).sum()
  scan = {"laser": np.full((4, 19), 10.0, np.float32)}
  assert beam(render.lidar_panel(scan, True, 100.0)) > 19 * 10
  assert beam(render.lidar_panel({"laser": np.zeros((4, 19), np.float32)}, False, 100.0)) == 0
  assert render.camera_panel({}, False).size == (render.PANEL, render.PANEL)


@pytest.mark.slow
def test_render_writes_a_gif_of_the_short_episode(run_dir, tmp_path):
  out = tmp_path / "rollout.gif"
  assert cli.main(["render", run_dir, "--steps", "5", "--sensors", "physical", "--out", str(out)]) == 0
  with Image.open(out) as gif:
    assert gif.n_frames == 6  # the start and 5 control steps
    assert gif.size == (render.CHASE_SIZE[0] + render.PANEL, render.CHASE_SIZE[1])
    gif.seek(5)
    frame = np.asarray(gif.convert("RGB"))
  chase = frame[30:, : render.CHASE_SIZE[0]]
  assert chase.std() > 10  # a rendered scene, not a blank
  lidar = frame[render.PANEL : 2 * render.PANEL, render.CHASE_SIZE[0] :]
  assert np.all(np.abs(lidar.astype(int) - render.BEAM).sum(-1) > 30)  # the failed laser draws no beams


@pytest.mark.slow
def test_drive_trace_summarises_one_deterministic_episode(run_dir, capsys):
  import os
  import sys

  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from experiments import drive_trace

  policy = load_policy(run_dir)
  t = drive_trace.trace(policy, 30)
  assert 1 <= len(t["done"]) <= 30 and t["physical"].shape == (len(t["done"]), 10)
  assert (t["done"][-1] == 1) == (len(t["done"]) < 30) and not t["done"][:-1].any()
  assert drive_trace.main([run_dir, "--steps", "30", "--rows", "5"]) == 0
  out = capsys.readouterr().out
  assert f"{len(t['done'])} steps" in out and "braking steps (accel < 0): " in out
  assert len(out.strip().splitlines()) == 2 + 1 + min(5, len(t["done"]))
  laser = drive_trace.trace(policy, 1, ("laser",), load_track("oval"))  # a sub-policy on another track
  env = policy.make_env(track=load_track("oval"), **config_lib.eval_env_options(policy.config, max_steps=2))
  obs = env.reset(jax.random.PRNGKey(0)).obs
  expected = policy.act(obs, jnp.asarray([s == "laser" for s in policy.sensors]))
  np.testing.assert_allclose(laser["action"][0], np.asarray(expected), rtol=1e-5, atol=1e-6)
  with pytest.raises(SystemExit):
    drive_trace.main([run_dir, "--sensors", "sonar"])


@pytest.mark.slow
def test_discounted_returns_mask_the_episode_end_and_print_a_row_per_checkpoint(run_dir, capsys):
  import os
  import sys

  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from experiments import discounted_returns as dr

  np.testing.assert_allclose(dr.discounted(np.array([[1.0, 1.0, 1.0, 0.0], [2.0, 0.0, 0.0, 4.0]]), 0.5), [1.75, 2.5])
  policy = load_policy(run_dir)
  out = dr.make_episodes(policy, STEPS)(policy.train_state, dr.start_keys(3))
  assert out["reward"].shape == (3, STEPS)
  for i in range(3):
    assert not out["reward"][i, out["steps"][i] :].any()  # nothing after the done step
    assert out["ended"][i] or out["steps"][i] == STEPS
  np.testing.assert_allclose(dr.discounted(out["reward"], 1.0), out["ret"], rtol=1e-5)  # the rollout's own sum
  row = dr.summary(out, (0.5, 0.9))
  assert row["gamma=0.5"] == pytest.approx(dr.discounted(out["reward"], 0.5).mean())
  assert (
    dr.main([run_dir, "--checkpoint", "last", "--gammas", "0.5", "0.9", "--episodes", "3", "--steps", str(STEPS)]) == 0
  )
  lines = capsys.readouterr().out.strip().splitlines()
  assert len(lines) == 1 + RUN.seeds and lines[1].split()[:2] == ["0", "last"]
  for bad in (["--gammas", "1.5"], ["--checkpoint", "best"]):  # the run has no best.npz (no evaluation)
    with pytest.raises(SystemExit) as exit_info:
      dr.main([run_dir] + bad)
    assert exit_info.value.code == 2


def test_row_groups_leave_the_camera_out_where_it_failed_and_the_noise_where_it_is_zero():
  sensors = ("physical", "laser", "camera")
  masks = np.repeat(np.asarray(sensor_dropout.dropping_configs(3)), 2, axis=0)  # (14, 3): 7 subsets x 2 levels
  sigmas = np.tile(np.array([[0.0, 0.0, 0.0], [0.1, 0.5, 20.0]], np.float32), (7, 1))
  groups = ev.row_groups(masks, sigmas, sensors, seeds=1, max_steps=10, split=True)
  assert sorted(np.concatenate([rows for rows, _, _ in groups]).tolist()) == list(range(14))
  for rows, env, noisy in groups:
    assert np.all(masks[rows, 2] == ("camera" in env))
    assert np.all((sigmas[rows] > 0).any(axis=1) == bool(noisy))
    assert set(noisy) <= set(env)
  assert {(env, noisy) for _, env, noisy in groups} == {
    (sensors, ()),
    (sensors, sensors),
    (("physical", "laser"), ()),
    (("physical", "laser"), ("physical", "laser")),
  }
  assert len(ev.row_groups(masks, sigmas, sensors, seeds=1, max_steps=10)) == 1  # small: one program
  assert len(ev.row_groups(masks, sigmas, sensors, seeds=20, max_steps=2500)) == 4
  assert ev.row_groups(masks[:, 2:], sigmas[:, 2:], ("camera",), 20, 2500, split=True)[0][1] == ("camera",)


def test_a_sensor_the_env_leaves_out_stays_out_of_what_the_policy_sees():
  obs = {"physical": np.ones(10, np.float32), "laser": np.full((4, 19), 7.0, np.float32)}
  sensors, sigma = ("physical", "laser", "camera"), np.array([0.0, 0.5, 20.0], np.float32)
  out = ev.policy_obs(jax.random.PRNGKey(0), obs, sensors, np.array([True, False, False]), sigma)
  assert set(out) == {"physical", "laser"} and not np.any(out["laser"])
  np.testing.assert_array_equal(out["physical"], obs["physical"])
