"""Tests for experiments/: the quick pipeline (`make experiments-quick`) end to end, once per module.

The module fixture runs `python -m experiments.run_all --profile test` (common.TEST: the quick
profile's 9 runs with shorter evaluation sweeps and reference episodes) into a temporary results
folder; every test then checks what it wrote. Small pure helpers are tested directly.
"""

import csv
import importlib
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image, ImageDraw

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

from experiments import common, plots, run_all  # noqa: E402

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
      assert set(c) == {"claim", "paper", "ours", "holds"} and c["holds"] in (True, False, None)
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
  assert "FAILED" not in report and "not run" not in report
  for number, stem, _ in run_all.EXPERIMENTS:
    assert f"Experiment {number} (" in report
    for c in _json(results, stem)["claims"]:
      assert c["claim"] in report
  for paper_number in ("51.7", "9.8", "1.651", "94.9", "0.1177"):
    assert paper_number in report


@pytest.mark.slow
def test_numbers_are_sane(results):
  curves = _json(results, "01_training_curves")["curves"]
  assert set(curves) == set(common.run_specs(PROFILE)) == set(common.run_specs(common.QUICK))
  assert _json(results, "01_training_curves")["evaluations"] == {name: {} for name in curves}  # eval_every=0
  for c in curves.values():
    assert len(c["steps"]) == 4 and c["steps"] == sorted(c["steps"])
  t1 = _json(results, "02_noise_robustness")["results"]["ddpg"]["rows"]
  for row in t1.values():
    assert np.isfinite(row["clean"]["score"]["mean"]) and np.isfinite(row["noisy"]["score"]["mean"])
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
  assert "run(s):" not in output and "training ddpg" not in output and os.path.getmtime(ckpt) == before


@pytest.mark.slow
def test_pooling_needs_one_architecture(results):
  runs = {n: common.load_run(results, n) for n in ("ddpg-physical", "ddpg-multi-sd")}
  with pytest.raises(ValueError, match="architecture"):
    common.pool_policies(runs)
  same = ("ddpg-multi-none", "ddpg-multi-sd")
  pooled, owners = common.pool_policies({n: common.load_run(results, n) for n in same})
  assert [p.seed for p in pooled] == [0, 1, 2, 3] and owners[2] == ("ddpg-multi-sd", 0)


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
  for bad in (dict(seeds=0), dict(algos=["sac"]), dict(algos=[])):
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
  assert drop(2.0, 1.0) == 50.0 and np.isnan(drop(-1.0, 0.5))
  failure = importlib.import_module("experiments.03_sensor_failure").random_failure
  cells = {"clean": {s: {"seed_means": [i, 2 * i]} for i, s in enumerate(common.CONFIGS)}}
  assert failure(cells)["seed_values"] == pytest.approx([3.0, 6.0])
  assert common.ratio(1.0, 0.0) != common.ratio(1.0, 0.0)  # NaN: no positive reference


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
