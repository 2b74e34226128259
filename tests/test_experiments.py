"""Tests for experiments/: the quick pipeline (`make experiments-quick`) end to end, once per module.

The module fixture runs `python -m experiments.run_all --profile test` (common.TEST: the quick
profile's 9 runs with shorter evaluation sweeps and reference episodes) into a temporary results
folder; every test then checks what it wrote. Small pure helpers are tested directly.
"""

import csv
import dataclasses
import importlib
import json
import os
import subprocess
import sys
import time
import types

import numpy as np
import pytest
from PIL import Image, ImageDraw

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

from experiments import common, competence, plots, previous, run_all, stats  # noqa: E402
from mjx_racer.training import presets  # noqa: E402

PROFILE = common.TEST


def _xla_flags() -> str:
  """conftest's XLA flags with LLVM's optimization level 0 instead of 1: the profile's short runs
  spend most of their time compiling (a camera training run of it, cold cache: 40 -> 32 s of CPU)."""
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_backend_optimization_level")]
  return " ".join(flags + ["--xla_backend_optimization_level=0"])


def _run(args, results):
  """Runs run_all in a subprocess, echoing its output; returns (status, output)."""
  cmd = [sys.executable, "-m", "experiments.run_all", "--profile", PROFILE.name, "--results", results] + args
  t0 = time.time()
  proc = subprocess.Popen(
    cmd,
    cwd=ROOT,
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), XLA_FLAGS=_xla_flags()),
  )
  lines = []
  for line in proc.stdout:
    lines.append(line)
    if line.startswith("[experiments"):
      print(f"  [{time.time() - t0:5.0f} s] {line.rstrip()}", flush=True)
  return proc.wait(), "".join(lines)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("results"))
  t0 = time.time()
  status, output = _run([], path)
  print(f"quick pipeline: {time.time() - t0:.0f} s")
  assert status == 0, output[-6000:]
  return path


def _json(results, stem):
  with open(os.path.join(results, f"{stem}.json")) as f:
    return json.load(f)


@pytest.mark.slow
def test_every_experiment_writes_json_markdown_and_figures(results):
  for number, stem, figures in run_all.EXPERIMENTS:
    data = _json(results, stem)
    assert data["experiment"] == number and data["profile"] == PROFILE.name
    assert data["claims"], f"experiment {number} states no claim"
    for c in data["claims"]:
      assert set(c) == {"claim", "paper", "ours", "verdict", "runs"}
      assert c["verdict"] in stats.VERDICTS + (None,) and c["runs"]
      assert set(c["runs"]) <= set(common.run_specs(PROFILE)), c["runs"]
      assert c["verdict"] is None or "[" in c["ours"], f"no interval in {c['ours']!r}"
    assert data["figures"] == list(figures)
    with open(os.path.join(results, f"{stem}.md")) as f:
      page = f.read()
    assert page.startswith("# Experiment") and "## Claims" in page and "| claim |" in page
    for png in figures:
      with Image.open(os.path.join(results, png)) as img:
        assert img.width >= 200 and img.height >= 100
        low, high = img.convert("L").getextrema()
        assert high - low > 50, f"{png} is blank"


@pytest.mark.slow
def test_report_puts_every_experiment_and_claim_beside_the_paper(results):
  with open(os.path.join(results, "REPORT.md")) as f:
    report = f.read()
  assert f"{PROFILE.name.capitalize()} profile: tiny budgets" in report and "mean nothing" in report
  seconds, runs = run_all.training_seconds(PROFILE, results)
  last_rows = []
  for name in common.run_specs(PROFILE):
    with open(os.path.join(common.run_dir(results, name), "metrics.csv")) as f:
      last_rows.append(list(csv.DictReader(f))[-1])
  assert runs == len(last_rows) == 9 and seconds == pytest.approx(sum(float(r["wall_time_s"]) for r in last_rows))
  assert f"The 9 run(s) trained for {seconds / 60:.1f} min in all" in report
  assert "The 8 experiment(s) took" in report and "in this invocation" not in report
  times = run_all.read_times(results)
  assert set(times) == {stem for _, stem, _ in run_all.EXPERIMENTS}
  for number, stem, _ in run_all.EXPERIMENTS:
    assert f"Experiment {number} (" in report and f" ({times[stem]['wall_s']:.0f} s)" in report
  assert "FAILED" not in report and "not run" not in report
  assert report.index("## Competence check") < report.index("## Claims")
  assert f"Runs trained (started or resumed) by the code of `{common.code_version()}` (9 run(s))." in report
  assert all(_json(results, stem)["commit"] == common.code_version() for _, stem, _ in run_all.EXPERIMENTS)
  comp = _json(results, "01_training_curves")["competence"]
  assert set(comp) == set(common.run_specs(PROFILE))
  for name, run in comp.items():
    assert set(run["lapped"]) == set(PROFILE.circuits())
    subsets = run["lapped"]["training"]
    assert len(subsets) == (1 if "-multi-" not in name else len(common.CONFIGS))
    k = PROFILE.seeds_of(common.run_specs(PROFILE)[name])
    assert all(len(v) == k and 0 <= min(v) <= max(v) <= PROFILE.eval_episodes for v in subsets.values())
  hold_line = next(line for line in report.splitlines() if "claim(s) hold" in line)
  assert "contradicted" in hold_line and "inconclusive" in hold_line and "not counted" in hold_line
  for number, stem, _ in run_all.EXPERIMENTS:
    assert f"Experiment {number} (" in report
    for c in _json(results, stem)["claims"]:
      assert c["claim"] in report
  for paper_number in ("51.7", "9.8", "1.651", "94.9", "0.1177"):
    assert paper_number in report
  earlier = previous.load()
  header = next(line for line in report.splitlines() if line.startswith("| exp | claim |"))
  assert header.endswith(f"| {previous.label(earlier)} |")
  rows = {line.split(" | ")[1]: line for line in report.splitlines() if line.startswith("| ") and " | " in line}
  for text, word in earlier["verdicts"].items():
    if text in rows:
      assert rows[text].endswith(f"| {word} |"), rows[text]
  assert any(row.endswith("| new claim |") for row in rows.values())  # the transfer circuit's claims


@pytest.mark.slow
def test_numbers_are_sane(results):
  curves = _json(results, "01_training_curves")["curves"]
  assert set(curves) == set(common.run_specs(PROFILE)) == set(common.run_specs(common.QUICK))
  assert _json(results, "01_training_curves")["evaluations"] == {name: {} for name in curves}  # eval_every=0
  for c in curves.values():
    assert len(c["steps"]) == 4 and c["steps"] == sorted(c["steps"])
  for c in curves.values():
    finite = [(i, lo, hi) for i, lo, hi in zip(c["iqm"], c["low"], c["high"]) if i is not None]  # JSON null: NaN
    assert finite and all(lo <= i <= hi for i, lo, hi in finite)
  t1 = _json(results, "02_noise_robustness")["results"]["ddpg"]["rows"]
  for policy, row in t1.items():
    assert np.isfinite(row["clean"]["score"]["mean"]) and np.isfinite(row["noisy"]["score"]["mean"])
    k = PROFILE.uni_seeds if policy == "meta" else PROFILE.seeds  # a meta-controller per uni-modal seed
    assert np.shape(row["clean"]["scores"]) == (k, PROFILE.eval_episodes)
  assert PROFILE.uni_seeds < PROFILE.seeds  # the profile covers baselines with fewer seeds
  t2 = _json(results, "04_sensitivity")["results"]
  for algo in ("ddpg", "naf"):
    for v in ("none", "sd"):
      assert t2[algo][v]["training"]["metric"]["mean"] > 0
  pca = _json(results, "05_latent_pca")["results"]
  for by_variant in pca.values():
    for shares in by_variant.values():
      values = [shares[f"pc{i}"]["mean"] for i in (1, 2, 3)]
      assert 0 <= values[2] <= values[1] <= values[0] <= 100 and sum(values) <= 100 + 1e-6
  variance = _json(results, "06_action_variance")["results"]
  assert all(v[a]["mean"] >= 0 for by in variance.values() for v in by.values() for a in ("steering", "acceleration"))
  remaining = _json(results, "07_sub_policies")["remaining"]["ddpg"]["training"]
  assert all(list(r) == common.CONFIGS for r in remaining.values())
  assert remaining["ddpg-multi-sd"]["physical+laser+camera"]["point"] == pytest.approx(1.0)
  saliency = _json(results, "08_saliency")["results"]
  for by in saliency.values():
    for v in by.values():
      for s in v.values():
        assert 0 <= s["side_share"]["mean"] <= 1 and 0 <= s["edge_overlap"]["mean"] <= 1


@pytest.mark.slow
def test_cached_runs_are_reused_not_retrained(results, capsys):
  """A second pass (in this process: experiment 1 compiles nothing) finds every run trained."""
  ckpt = os.path.join(common.run_dir(results, "ddpg-multi-sd"), "checkpoint.npz")
  before = os.path.getmtime(ckpt)
  capsys.readouterr()
  status = run_all.main(["--profile", PROFILE.name, "--results", results, "--only", "1"])
  output = capsys.readouterr().out
  assert status == 0, output[-3000:]
  assert "experiment 1 done" in output
  with open(os.path.join(results, "REPORT.md")) as f:
    report = f.read()
  assert "The 8 experiment(s) took" in report and "(1 of them," in report and "in this invocation)" in report
  assert run_all.main(["--profile", PROFILE.name, "--results", results, "--report-only"]) == 0
  with open(os.path.join(results, "REPORT.md")) as f:
    report = f.read()
  assert "rewritten from the results' JSON files" in report and "min for this invocation" not in report
  assert "The 8 experiment(s) took" in report and "in this invocation)" not in report
  assert "run(s):" not in output and "training ddpg" not in output and os.path.getmtime(ckpt) == before


@pytest.mark.slow
def test_pooling_needs_one_architecture(results):
  runs = {n: common.load_run(results, n) for n in ("ddpg-physical", "ddpg-multi-sd")}
  with pytest.raises(ValueError, match="architecture"):
    common.pool_policies(runs)
  same = ("ddpg-multi-none", "ddpg-multi-sd")
  pooled, owners = common.pool_policies({n: common.load_run(results, n) for n in same})
  assert [p.seed for p in pooled] == [0, 1, 2, 3] and owners[2] == ("ddpg-multi-sd", 0)


def test_runs_that_differ_in_dropout_and_distillation_pool_as_one_architecture():
  """A Sensor Dropout run distils at its end and a run without it does not; both act alike."""
  sd = presets.resolve("cpu-default")
  assert sd.distill_updates > 0 and sd.agent.dropout == "sensor"
  none = dataclasses.replace(sd, distill_updates=0, agent=dataclasses.replace(sd.agent, dropout="none"))
  assert common.act_config(sd) == common.act_config(none)
  wider = dataclasses.replace(none, agent=dataclasses.replace(none.agent, hidden=none.agent.hidden * 2))
  assert common.act_config(wider) != common.act_config(none)


def test_a_sweep_evaluates_the_noisy_level_only_for_the_sd_run_on_the_training_circuit(tmp_path, monkeypatch):
  names = common.group_runs(PROFILE, "ddpg")
  calls = []

  def fake_evaluate(policies, noise, **kwargs):
    calls.append(([p.run for p in policies], noise, kwargs["tracks"]))
    raw = lambda v: {k: [[v, v]] * len(policies) for k in ("score", "laps", "progress", "off_track")}
    return {"tracks": {"t": {"0": {s: {"raw": raw(float(len(calls)))} for s in common.CONFIGS}}}}

  monkeypatch.setattr(common, "_sweep_key", lambda profile, results, names, role: role)
  seeds = lambda name: [types.SimpleNamespace(run=name, seed=k, sensors=common.SENSORS) for k in range(2)]
  monkeypatch.setattr(common, "load_run", lambda results, name: seeds(name))
  pool = lambda runs: ([p for ps in runs.values() for p in ps], [(p.run, p.seed) for ps in runs.values() for p in ps])
  monkeypatch.setattr(common, "pool_policies", pool)
  monkeypatch.setattr(common, "noise_levels", lambda profile, sensors=(): {"clean": 0.0, "noisy": {"laser": 1.0}})
  monkeypatch.setattr(common.ev, "evaluate", fake_evaluate)
  training = common.sweep(PROFILE, str(tmp_path), names, "training")
  assert [c[:2] for c in calls] == [
    ([n for n in names for _ in range(2)], [0.0]),
    (["ddpg-multi-sd"] * 2, [{"laser": 1.0}]),
  ]
  assert set(training["ddpg-multi-sd"]) == {"clean", "noisy"}
  assert all(set(training[n]) == {"clean"} for n in names if n != "ddpg-multi-sd")
  assert training["ddpg-multi-sd"]["noisy"]["laser"]["scores"] == [[2.0, 2.0]] * 2  # the second call's cells
  assert common.sweep(PROFILE, str(tmp_path), names, "training") == training and len(calls) == 2  # cached
  testing = common.sweep(PROFILE, str(tmp_path), names, "testing")
  assert len(calls) == 3 and calls[-1][1] == [0.0] and all(set(testing[n]) == {"clean"} for n in names)


def test_pillow_figures_without_matplotlib(tmp_path, monkeypatch):
  monkeypatch.setenv("MJX_RACER_PLOTS", "pillow")
  assert plots.backend() == "pillow"
  x = np.arange(5)
  paths = [
    plots.line_panels(
      str(tmp_path / "l.png"), [{"title": "a", "series": [{"label": "s", "x": x, "y": x**2}]}], "x", "y"
    ),
    plots.bar_panels(
      str(tmp_path / "b.png"),
      [{"title": "b", "groups": ["g1", "g2"], "series": [{"label": "s", "values": [1.0, -2.0]}]}],
      "y",
    ),
    plots.scatter_panels(
      str(tmp_path / "s.png"), [{"title": "c", "points": [{"label": "p", "x": x, "y": -x}]}], "x", "y"
    ),
  ]
  for path in paths:
    with Image.open(path) as img:
      low, high = img.convert("L").getextrema()
      assert img.width >= 400 and high - low > 50


def test_pillow_draws_long_labels_whole(tmp_path, monkeypatch):
  monkeypatch.setenv("MJX_RACER_PLOTS", "pillow")
  ylabel, legend = "normalized reward (mean over seeds)", "physical+laser+camera with SD"
  path = plots.line_panels(
    str(tmp_path / "l.png"),
    [{"title": "a", "series": [{"label": legend, "x": np.arange(3), "y": np.arange(3.0)}]}],
    "x",
    ylabel,
  )
  with Image.open(path) as img:
    ink = np.asarray(img.convert("L")) < 128
    measure = ImageDraw.Draw(img)
    rows = np.nonzero(ink[:, :16].any(axis=1))[0]  # the turned y label, left of the tick values
    assert rows.size and rows[-1] - rows[0] >= 0.9 * measure.textlength(ylabel)
    left, right = plots.MARGIN + 2, plots.PANEL_W - 13  # inside the plot box's outline
    cols = left + np.nonzero(ink[24 + 20 + 4 : 24 + 20 + 14, left:right].any(axis=0))[0]
    assert right - cols[0] >= measure.textlength(legend)


def test_narrow_keeps_only_the_asked_runs_and_seeds():
  small = common.narrow(common.FULL, seeds=1, algos=["ddpg"])
  names = set(common.run_specs(small))
  assert names == {n for n in common.run_specs(common.FULL) if n.startswith("ddpg-")} and len(names) == 8
  assert small.seeds == 1 and all(
    c.seeds == 1 for c in (common.train_config(small, s) for s in common.run_specs(small).values())
  )
  assert "narrowed: 1 seed(s); only ddpg" in common.profile_note(small)
  assert common.narrow(common.FULL) is common.FULL
  assert {common.train_config(common.FULL, spec).seeds for spec in common.run_specs(common.FULL).values()} == {5}
  mixed = common.narrow(common.FULL, uni_seeds=3)
  seeds = {name: common.train_config(mixed, spec).seeds for name, spec in common.run_specs(mixed).items()}
  assert {n for n, k in seeds.items() if k == 3} == {f"{a}-{s}" for a in mixed.uni_algos for s in common.SENSORS}
  assert {k for n, k in seeds.items() if "-multi-" in n} == {5}
  assert "5 seed(s) per multimodal run and 3 per uni-modal one" in common.profile_note(mixed)
  assert "narrowed: 3 seed(s) per uni-modal run" in common.profile_note(mixed)
  assert common.narrow(mixed, seeds=2).uni_seeds is None  # --seeds alone: every run
  with pytest.raises(ValueError, match="uni_seeds"):
    dataclasses.replace(common.FULL, uni_seeds=0)
  for bad in (dict(seeds=0), dict(uni_seeds=0), dict(algos=["sac"]), dict(algos=[])):
    with pytest.raises(ValueError, match="seeds|algos"):
      common.narrow(common.FULL, **bad)
  with pytest.raises(SystemExit, match="algos"):
    run_all.main(["--profile", "quick", "--algos", "sac", "--report-only"])


def test_training_evaluations_pick_each_seeds_best_and_last_and_count_the_lapping_ones():
  curves = importlib.import_module("experiments.01_training_curves")
  nan = float("nan")

  def row(seed, steps, ret=nan, laps=nan, progress=nan):
    return dict(
      seed=float(seed),
      env_steps=float(steps),
      eval_return=ret,
      eval_laps=laps,
      eval_progress=progress,
      eval_lap_time=120.0 if laps > 0 else 0.0,
    )

  rows = [
    row(0, 100),
    row(1, 100),  # a logging row without an evaluation
    row(0, 200, 50.0, 0.0, 400.0),
    row(1, 200, 900.0, 0.5, 2100.0),
    row(1, 300, 600.0, 1.0, 1900.0),
    row(0, 400, 700.0, 1.25, 3600.0),
    row(1, 400, 10.0, 0.0, 2500.0),
    row(2, 100),
  ]
  evals = curves.evaluations(rows)
  assert set(evals) == {"0", "1"}  # seed 2 never evaluated
  assert evals["0"]["count"] == 2 and evals["0"]["lapping"] == 1
  assert (
    evals["0"]["best"]
    == evals["0"]["last"]
    == dict(env_steps=400.0, **{"return": 700.0}, progress=3600.0, laps=1.25, lap_time=120.0)
  )
  # seed 1: best by laps before return (as best.npz), not by return (200) or progress (400)
  assert evals["1"]["best"]["env_steps"] == 300.0 and evals["1"]["last"]["progress"] == 2500.0
  assert evals["1"]["count"] == 3 and evals["1"]["lapping"] == 2
  table = curves.evaluation_table({"run-a": evals, "run-b": {}})
  assert (
    "| run-a | 3,600 (1.25 laps/ep) at 0.4k, 1,900 (1 laps/ep) at 0.3k | 3,600 (1.25 laps/ep), 2,500 | 1/2, 2/3 |"
    in table
  )
  assert "| run-b | no evaluation |" in table
  assert "lapping episode in 2 of 2 seeds, the last in 1." in table


def test_metric_helpers():
  sensitivity = importlib.import_module("experiments.04_sensitivity").sensitivity
  t, per_dim = sensitivity(np.array([[3.0, 4.0, 5.0], [6.0, 8.0, 5.0]]), (10, 52, 512))
  assert t == pytest.approx(1.5) and per_dim == pytest.approx(1.5 * np.sqrt(512 / 62))
  pca = importlib.import_module("experiments.05_latent_pca").pca
  points = np.random.default_rng(0).normal(size=(50, 8)) * np.arange(1, 9)
  shares, proj = pca(points)
  assert shares[0] > shares[1] > shares[2] and shares.sum() < 100 and proj.shape == (50, 2)
  line = np.outer(np.arange(20.0), np.ones(4))
  assert pca(line)[0][0] == pytest.approx(100.0)
  drop = importlib.import_module("experiments.02_noise_robustness").drop_percent
  assert drop([[2.0]], [[1.0]]) == 50.0 and np.isnan(drop([[-1.0]], [[0.5]]))
  failure = importlib.import_module("experiments.03_sensor_failure").random_failure
  cells = {"clean": {s: {"scores": [[i, 0.0], [2 * i, 1.0]]} for i, s in enumerate(common.CONFIGS)}}
  assert failure(cells) == pytest.approx(np.array([[3.0, 0.0], [6.0, 1.0]]))  # per episode, over the 7 subsets
  closer = importlib.import_module("experiments.04_sensitivity").closer_to_one
  assert closer([[1.1]], [[2.0]]) > 0 > closer([[3.0]], [[0.9]]) and np.isnan(closer([[0.0]], [[1.0]]))
  assert np.isnan(stats.ratio_of_iqms(np.ones((2, 2)), np.zeros((2, 2))))  # NaN: no positive reference


def test_competence_marks_the_claims_of_runs_that_do_not_drive(monkeypatch):
  """A run drives when at least half of its full-sensor training-circuit episodes lap; the report
  does not count a claim that compares one that does not."""
  lapped = {
    "ddpg-multi-sd": {"physical+laser+camera": [4, 2], "physical": [0, 0]},  # 6 of 8: drives
    "ddpg-multi-none": {"physical+laser+camera": [3, 0], "physical": [0, 0]},  # 3 of 8: does not
  }

  def fake_sweep(profile, results, names, role):
    return {n: {"clean": {s: {"lapped": v} for s, v in lapped[n].items()}} for n in names}

  small = common.dataclasses.replace(
    common.QUICK, eval_episodes=4, uni_algos=(), multi_variants=(("ddpg", ("none", "sd")),)
  )
  monkeypatch.setattr(common, "sweep", fake_sweep)
  comp = competence.measure(small, "unused")
  assert comp["ddpg-multi-sd"]["drives"] and not comp["ddpg-multi-none"]["drives"]
  assert competence.failing_runs({"runs": ["ddpg-multi-sd", "ddpg-multi-none"]}, comp) == ["ddpg-multi-none"]
  assert competence.failing_runs({"runs": ["ddpg-multi-sd"]}, comp) == []
  table = competence.table(comp)
  assert "| ddpg-multi-none | training | **no** | 3, 0 of 4 | 0, 0 of 4 |" in table
  cell = run_all._verdict_cell({"verdict": "holds", "runs": ["ddpg-multi-none", "ddpg-multi-sd"]}, comp)
  assert cell == "not counted (holds): ddpg-multi-none does not drive"
  assert run_all._verdict_cell({"verdict": "inconclusive", "runs": ["ddpg-multi-sd"]}, comp) == "inconclusive"


def test_a_failed_training_run_does_not_stop_the_others(tmp_path, monkeypatch):
  trained = []

  def fake_train(job):
    if job[0] == "ddpg-laser":
      raise RuntimeError("diverged")
    trained.append(job[0])

  monkeypatch.setattr(common, "_train_job", fake_train)
  with pytest.raises(RuntimeError, match="ddpg-laser"):
    common.ensure_runs(common.QUICK, str(tmp_path), jobs=1)
  assert sorted(trained) == sorted(n for n in common.run_specs(common.QUICK) if n != "ddpg-laser")
  common.ensure_runs(common.QUICK, str(tmp_path), jobs=1)  # each run is tried once per process
  assert len(trained) == len(common.run_specs(common.QUICK)) - 1


def test_a_stale_run_stops_the_pass_unless_retrain_stale(tmp_path, monkeypatch):
  """A run whose config.json differs from the profile's is neither deleted nor trained without
  retrain_stale; with it, it is trained again, and every start is recorded with its commit."""
  trained = []
  monkeypatch.setattr(common, "_train_job", lambda job: trained.append(job[0]))
  stale = common.run_dir(str(tmp_path), "ddpg-laser")
  os.makedirs(stale)
  with open(os.path.join(stale, "config.json"), "w") as f:
    json.dump({"steps": 1}, f)
  with pytest.raises(ValueError, match="ddpg-laser.*--retrain-stale"):
    common.ensure_runs(common.QUICK, str(tmp_path), jobs=1)
  assert trained == [] and os.path.isfile(os.path.join(stale, "config.json"))
  common.ensure_runs(common.QUICK, str(tmp_path), jobs=1, retrain_stale=True)
  assert sorted(trained) == sorted(common.run_specs(common.QUICK)) and not os.path.exists(stale)
  (entry,) = common.run_code(str(tmp_path), "ddpg-laser")
  assert entry["commit"] == common.code_version() and entry["resumed"] is False
  assert run_all.training_code(common.QUICK, str(tmp_path)).startswith(
    f"Runs trained (started or resumed) by the code of `{common.code_version()}` (9 run(s))."
  )


def test_the_report_shows_moved_verdicts_and_the_persons_note(tmp_path):
  claims = [
    {"claim": "a", "verdict": "inconclusive"},
    {"claim": "b", "verdict": "holds"},
    {"claim": "c", "verdict": "holds"},
  ]
  before = {"a": "held", "b": "did not hold", "c": "held"}.get
  text = run_all.since_previous(str(tmp_path), "03_x", claims, lambda c: before(c["claim"]))
  assert "Verdicts that moved: a (held -> inconclusive); b (did not hold -> holds)." in text
  assert "_No note yet: write what changed and why in `notes/03_x.md`._" in text
  os.makedirs(tmp_path / "notes")
  (tmp_path / "notes" / "03_x.md").write_text("The camera-free sub-policies now drive.\n")
  assert "The camera-free sub-policies now drive." in run_all.since_previous(
    str(tmp_path), "03_x", claims[2:], lambda c: before(c["claim"])
  )
  assert run_all.since_previous(str(tmp_path), "04_y", claims[2:], lambda c: before(c["claim"])) == ""


def test_compile_times_reads_jax_compile_logs_and_names_the_runs(capsys):
  from experiments import compile_times

  rows = []
  for message in (
    "Finished tracing train_chunk for jit in 4.37 sec",
    "Finished XLA compilation of jit(train_chunk) in 14.2 sec",
    "Finished jaxpr to MLIR module conversion jit(train_chunk) in 1.0 sec",
    "Finished XLA compilation of jit(add) in 0.01 sec",
  ):
    m = compile_times.PATTERN.search(message)
    if m:
      rows.append((m.group(1), m.group(2), float(m.group(3))))
  assert rows == [
    ("tracing", "train_chunk", 4.37),
    ("XLA compilation of", "train_chunk", 14.2),
    ("XLA compilation of", "add", 0.01),
  ]
  with pytest.raises(SystemExit) as stop:
    compile_times.main(["ddpg-multi-warp"])
  assert stop.value.code == 2 and "ddpg-multi-sd" in capsys.readouterr().err


def test_previous_verdicts_keep_each_claims_earlier_word(tmp_path):
  old, new = tmp_path / "old", tmp_path / "new"
  old.mkdir(), new.mkdir()
  claims = [{"claim": "a", "holds": True}, {"claim": "b", "holds": False}, {"claim": "c", "holds": None}]
  (old / "01_x.json").write_text(json.dumps({"claims": claims}))
  (new / "03_y.json").write_text(json.dumps({"claims": [{"claim": "d", "verdict": "contradicted"}]}))
  (new / "notes.json").write_text(json.dumps({"claims": [{"claim": "ignored", "holds": True}]}))
  kept = previous.extract({str(old): "abc1234", str(new): "def5678"})
  assert kept["verdicts"] == {"a": "held", "b": "did not hold", "c": "not measured", "d": "contradicted"}
  assert previous.label(kept) == "earlier pass (old at abc1234, new at def5678)"
  (new / "04_z.json").write_text(json.dumps({"claims": [{"claim": "a", "holds": True}]}))
  with pytest.raises(ValueError, match="twice"):
    previous.extract({str(old): "abc1234", str(new): "def5678"})
  with pytest.raises(ValueError, match="no experiment JSON"):
    previous.extract({str(tmp_path / "missing"): "abc1234"})
  (old / "01_x.json").write_text(json.dumps({"claims": [{"claim": "a", "holds": "yes"}]}))
  with pytest.raises(ValueError, match="'holds' must be"):
    previous.extract({str(old): "abc1234"})


def test_kept_previous_verdicts_are_the_committed_passes():
  """experiments/previous_pass.json holds one word per claim of each committed pass it names."""
  kept = previous.load()
  assert kept is not None and kept["passes"]
  folders = [os.path.join(ROOT, p["folder"]) for p in kept["passes"]]
  if all(os.path.isdir(f) for f in folders):
    assert previous.extract({f: p["commit"] for f, p in zip(folders, kept["passes"])})["verdicts"] == kept["verdicts"]
  assert set(kept["verdicts"].values()) <= set(previous.WORDS.values()) | set(stats.VERDICTS)


def test_experiment_times_outlive_the_invocation_that_measured_them(tmp_path):
  """A report written by --report-only, or after a resumed --only pass, still gives each
  experiment's time, from results/experiment_times.json."""
  results, stems = str(tmp_path), [stem for _, stem, _ in run_all.EXPERIMENTS]
  assert run_all.read_times(results) == {} and run_all._experiments_time(results, {}) == ""
  run_all.record_time(results, stems[0], 100.0)
  run_all.record_time(results, stems[1], 50.0)
  run_all.record_time(results, stems[0], 120.0)
  assert run_all.read_times(results)[stems[0]]["wall_s"] == 120.0
  assert run_all.experiment_seconds(results, {}) == {1: 120.0, 2: 50.0}
  assert run_all._experiments_time(results, {}) == " The 2 experiment(s) took 2.8 min, each its last run."
  status = {2: {"ok": True, "wall_s": 60.0}, 3: {"ok": False, "wall_s": 5.0}}
  assert run_all.experiment_seconds(results, status) == {1: 120.0, 2: 60.0}
  assert run_all._experiments_time(results, status).endswith("(1 of them, 1.0 min, in this invocation).")
  assert run_all._experiments_time(results, {1: {"ok": True, "wall_s": 60.0}, 2: {"ok": True, "wall_s": 60.0}}) == (
    " The 2 experiment(s) took 2.0 min, each its last run."
  )
