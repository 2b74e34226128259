"""Runs the paper's 8 experiments in order and writes results/REPORT.md (host code).

    python -m experiments.run_all --profile quick [--results DIR] [--only 1 3] [--jobs 2]
    python -m experiments.run_all --profile full          # hours on a 2-core CPU
    python -m experiments.run_all --profile full --seeds 1 --algos ddpg --jobs 2   # a first look
    python -m experiments.run_all --report-only           # REPORT.md from the JSON already there

All runs are trained first (results/runs/, reused when their config is unchanged; a run whose
configuration changed stops the pass unless --retrain-stale), then each experiment reads them.
An experiment that fails is reported in REPORT.md and makes the exit status 1; the others still
run. The report names the commits that trained the runs and wrote each experiment, and places
a person's note from results/notes/<experiment>.md in that experiment's section.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import time
import traceback
from typing import Callable, Optional, Sequence

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, competence, plots, previous, stats  # noqa: E402

EXPERIMENTS = (
  (1, "01_training_curves", ("01_training_curves.png",)),
  (2, "02_noise_robustness", ("02_noise_robustness.png",)),
  (3, "03_sensor_failure", ("03_sensor_failure.png",)),
  (4, "04_sensitivity", ("04_sensitivity.png",)),
  (5, "05_latent_pca", ("05_latent_pca.png",)),
  (6, "06_action_variance", ("06_action_variance.png",)),
  (7, "07_sub_policies", ("07_sub_policies.png",)),
  (8, "08_saliency", ("08_saliency_laser.png", "08_saliency_camera.png")),
)
"""(number, module / output stem, figures) of every experiment."""

DIFFERENCES = """\
- Simulator: a MuJoCo MJX car with a combined-slip tire model on our `training` / `testing` circuits,
  not TORCS; the reward is the paper's (Lau's TORCS reward with the side-drift penalty), so scores
  are comparable in kind but not in scale (the paper's are x1e4 over long episodes).
- Budgets: the paper trains for millions of steps per policy; the `full` profile uses the
  cpu-default preset (160k env steps per seed; NAF runs cpu-naf), the whole budget (without
  `stop_when_lapped`). At that budget not every run's last checkpoints lap: the competence check
  above says which drive, and Experiment 1's second table lists, per run and seed, the best and the
  last evaluation during training and how many of them lapped; the other experiments use the last
  checkpoints, so claims about trained behaviour are tested on policies far less trained than the
  paper's.
- Sensors: our multimodal policy stacks 4 frames of every sensor (the paper's multimodal state uses
  the current frame only).
- Definitions we had to choose (each experiment's page says how): the meta-controller's objective
  and data, the noise sigmas, the normalization of Fig. 4 and Fig. 7, the norm in the sensitivity
  metric, the reference states (a scripted centerline driver, the same for every policy)."""


def run_experiment(module: str, profile: common.Profile, results: str) -> dict:
  """Imports experiments.<module> and runs its main; returns {'ok', 'wall_s', 'error'}."""
  t0 = time.time()
  try:
    importlib.import_module(f"experiments.{module}").main(profile, results)
    return {"ok": True, "wall_s": time.time() - t0, "error": None}
  except Exception:  # noqa: BLE001 - report it and go on with the next experiment
    traceback.print_exc()
    return {"ok": False, "wall_s": time.time() - t0, "error": traceback.format_exc(limit=4)}


def _load(results: str, stem: str):
  path = os.path.join(results, f"{stem}.json")
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    return json.load(f)


def _demote(markdown: str) -> str:
  """An experiment page without its title and with headings one level down."""
  lines = markdown.splitlines()[1:]
  return "\n".join("#" + line if line.startswith("#") else line for line in lines).strip()


def training_seconds(profile: common.Profile, results: str) -> tuple:
  """(seconds, runs): the summed training wall time of the profile's runs that have a metrics.csv,
  each run's last `wall_time_s` (it counts on across resumes), whichever pass trained them."""
  total, runs = 0.0, 0
  for name in common.run_specs(profile):
    if os.path.isfile(os.path.join(common.run_dir(results, name), "metrics.csv")):
      times = [r["wall_time_s"] for r in common.read_metrics(results, name) if math.isfinite(r["wall_time_s"])]
      total, runs = total + (times[-1] if times else 0.0), runs + 1
  return total, runs


def training_code(profile: common.Profile, results: str) -> str:
  """Which commits trained the profile's runs (results/runs/_code), for the report's header."""
  by_commit, unknown = {}, []
  for name in common.run_specs(profile):
    entries = common.run_code(results, name)
    for commit in dict.fromkeys(e["commit"] for e in entries):
      by_commit.setdefault(commit, []).append(name)
    if not entries and os.path.isdir(common.run_dir(results, name)):
      unknown.append(name)
  parts = [f"`{c}` ({len(n)} run(s){': ' + ', '.join(n) if len(by_commit) > 1 else ''})" for c, n in by_commit.items()]
  text = "Runs trained (started or resumed) by the code of " + ", ".join(parts) + "." if parts else ""
  if unknown:
    text += f" Not recorded for {', '.join(unknown)} (trained before the record existed)."
  return text.strip()


TIMES = "experiment_times.json"
"""results/experiment_times.json: each experiment's wall time in its last successful run, so that a
report written later (`--report-only`, or a pass resumed with `--only`) still states it."""


def read_times(results: str) -> dict:
  """{stem: {'wall_s', 'finished', 'commit'}} of the experiments that have finished ({} if none)."""
  path = os.path.join(results, TIMES)
  if not os.path.isfile(path):
    return {}
  with open(path) as f:
    return json.load(f)


def record_time(results: str, stem: str, wall_s: float) -> None:
  """Keeps the experiment's wall time in results/experiment_times.json."""
  times = read_times(results)
  times[stem] = {
    "wall_s": round(wall_s, 1),
    "finished": time.strftime("%Y-%m-%d %H:%M"),
    "commit": common.code_version(),
  }
  tmp = os.path.join(results, TIMES + ".tmp")
  with open(tmp, "w") as f:
    json.dump(times, f, indent=1, sort_keys=True)
  os.replace(tmp, os.path.join(results, TIMES))


def experiment_seconds(results: str, status: dict) -> dict:
  """{number: wall seconds} of every experiment that has finished: from this invocation where it
  ran, else from results/experiment_times.json."""
  times, out = read_times(results), {}
  for number, stem, _ in EXPERIMENTS:
    st = status.get(number)
    if st is not None:
      if st["ok"]:
        out[number] = st["wall_s"]
    elif stem in times:
      out[number] = times[stem]["wall_s"]
  return out


def _experiments_time(results: str, status: dict) -> str:
  """' The N experiments took M min, each its last run (K of them, J min, in this invocation).'
  (empty when none has finished; no parenthesis when this invocation ran all or none of them)."""
  seconds = experiment_seconds(results, status)
  if not seconds:
    return ""
  ran = [st["wall_s"] for number, st in status.items() if number != 0 and st["ok"]]
  text = f" The {len(seconds)} experiment(s) took {sum(seconds.values()) / 60:.1f} min, each its last run"
  if len(ran) in (0, len(seconds)):
    return text + "."
  return text + f" ({len(ran)} of them, {sum(ran) / 60:.1f} min, in this invocation)."


NOT_COUNTED = "not counted"
"""How the claims table marks a claim that compares a run that does not drive."""


def _verdict_cell(claim: dict, comp: dict) -> str:
  """The claim's verdict, or 'not counted (verdict): RUNS do not drive'."""
  text = common.verdict_text(claim["verdict"])
  failing = competence.failing_runs(claim, comp)
  if not failing:
    return text
  return f"{NOT_COUNTED} ({text}): {', '.join(failing)} {'does' if len(failing) == 1 else 'do'} not drive"


NOTES_DIR = "notes"
"""results/notes/<experiment stem>.md: a person's paragraph on what changed since the previous
pass and why; the report places it in the experiment's section (reruns keep it)."""
MOVED = {"held": ("contradicted", "inconclusive"), "did not hold": ("holds",)}
"""Verdicts of the previous pass (difference of means) and the new verdicts that count as moved."""


def moved(claims: Sequence[dict], before: Callable) -> list:
  """The claims whose verdict moved since the previous pass: held before and does not hold now,
  or did not hold before and holds now."""
  return [c for c in claims if c["verdict"] in MOVED.get(before(c), ())]


def since_previous(results: str, stem: str, claims: Sequence[dict], before: Optional[Callable]) -> str:
  """The experiment's 'Since the previous pass' paragraph: the person's note, and the claims
  whose verdict moved (a reminder to write the note where there is none)."""
  path, note = os.path.join(results, NOTES_DIR, f"{stem}.md"), ""
  if os.path.isfile(path):
    with open(path) as f:
      note = f.read().strip()
  shifted = moved(claims, before) if before else []
  if not note and not shifted:
    return ""
  lines = ["### Since the previous pass", ""]
  if shifted:
    lines += [
      "Verdicts that moved: " + "; ".join(f"{c['claim']} ({before(c)} -> {c['verdict']})" for c in shifted) + ".",
      "",
    ]
  lines.append(note or f"_No note yet: write what changed and why in `{NOTES_DIR}/{stem}.md`._")
  return "\n".join(lines) + "\n\n"


def report(profile: common.Profile, results: str, status: dict, wall_s: float) -> str:
  """Writes results/REPORT.md: every claim of the paper beside our number, then each experiment."""
  trained_s, runs = training_seconds(profile, results)
  lines = [
    "# Sensor Dropout experiments: our numbers beside the paper's",
    "",
    f"Profile {common.profile_label(profile)}, commit `{common.code_version()}`, "
    f"written {time.strftime('%Y-%m-%d %H:%M')}, "
    + (
      f"{wall_s / 60:.1f} min for this invocation (a pass trains only the runs it does not find, and "
      "reuses cached sweeps); "
      if status
      else "rewritten from the results' JSON files (`--report-only`); "
    )
    + f"figures drawn with {plots.backend()}. The {runs} run(s) trained for {trained_s / 60:.1f} min "
    "in all (the sum of each run's own wall time in its metrics.csv, over resumes; runs trained side by "
    "side with `--jobs` overlap in time)." + _experiments_time(results, status),
    "",
    training_code(profile, results),
    "",
  ]
  if profile.name in common.TINY_PROFILES:
    lines += [
      f"> **{profile.name.capitalize()} profile: tiny budgets (a few hundred env steps per run, the `tiny` track for every "
      "circuit). These numbers only show that the pipeline works end to end; they mean nothing "
      "about the paper's claims. Run `make experiments` for the full profile.**",
      "",
    ]
  first = _load(results, EXPERIMENTS[0][1]) or {}
  comp = first.get("competence", {})
  if comp:
    lines += [
      "## Competence check: do the last checkpoints drive?",
      "",
      competence.caption(profile, comp),
      "",
      competence.table(comp),
      "",
    ]
  lines += [
    common.profile_note(profile, warn=False),
    "",
    "## Where we differ from the paper",
    "",
    DIFFERENCES,
    "",
    "## Claims",
    "",
  ]
  rows, sections, seconds = [], [], experiment_seconds(results, status)
  earlier = previous.load()
  before = (lambda c: earlier["verdicts"].get(c["claim"], "new claim")) if earlier else (lambda c: "")
  if status.get(0):
    rows.append(["-", "training", "", "", "FAILED: " + status[0]["error"], ""])
  for number, stem, figures in EXPERIMENTS:
    data, st = _load(results, stem), status.get(number)
    if st is not None and not st["ok"]:
      rows.append([f"{number}", "experiment failed", "", "", "see below", ""])
      sections.append(f"## Experiment {number}: FAILED\n\n```\n{st['error']}\n```")
      continue
    if data is None:
      rows.append([f"{number}", "not run", "", "", "", ""])
      sections.append(f"## Experiment {number}: not run")
      continue
    for c in data["claims"]:
      rows.append([f"{number}", c["claim"], c["paper"], c["ours"], _verdict_cell(c, comp), before(c)])
    if not data["claims"]:
      rows.append([f"{number}", "no claim measurable with this profile's runs", "", "", "not measured", ""])
    with open(os.path.join(results, f"{stem}.md")) as f:
      page = _demote(f.read())
    took = f" ({seconds[number]:.0f} s)" if number in seconds else ""
    written = f" Written by the code of `{data['commit']}`." if data.get("commit") else ""
    sections.append(
      f"## {data['title']}{took}\n\nFiles: `{stem}.json`, `{stem}.md`, "
      f"{', '.join(f'`{x}`' for x in figures)}.{written}\n\n"
      + since_previous(results, stem, data["claims"], before if earlier else None)
      + page
    )
  headers = ["exp", "claim", "paper", "ours", "verdict"] + ([previous.label(earlier)] if earlier else [])
  lines.append(common.md_table(headers, [r if earlier else r[:5] for r in rows]))
  count = {v: sum(r[4] == v for r in rows) for v in stats.VERDICTS}
  uncounted = sum(r[4].startswith(NOT_COUNTED) for r in rows)
  lines += [
    "",
    f"{count['holds']} claim(s) hold, {count['contradicted']} are contradicted, {count['inconclusive']} are "
    f"inconclusive, {uncounted} are not counted (a run they compare does not drive), "
    f"{len(rows) - sum(count.values()) - uncounted} not measured in this pass. A claim holds when the 95% "
    "interval of its effect (IQM over seeds and episodes, stratified bootstrap) excludes no effect in the "
    "paper's direction, is contradicted when it excludes it in the other direction, and is inconclusive "
    "otherwise."
    + (
      f" The last column is the verdict of the same claim in the {previous.label(earlier)}, judged by the "
      "difference of means alone (experiments/previous_pass.json)."
      if earlier
      else ""
    ),
    "",
  ] + sections
  path = os.path.join(results, "REPORT.md")
  with open(path, "w") as f:
    f.write("\n".join(lines).rstrip() + "\n")
  common.log(f"wrote {path}")
  return path


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description="Run the paper's experiments and write results/REPORT.md")
  parser.add_argument("--profile", choices=sorted(common.PROFILES), default="quick")
  parser.add_argument("--results", help=f"results folder (default ${common.RESULTS_ENV} or results)")
  parser.add_argument("--only", type=int, nargs="+", help="experiment numbers to run (default: all)")
  parser.add_argument("--jobs", type=int, help="training processes side by side (default: the profile's)")
  parser.add_argument("--seeds", type=int, help="seeds per run (default: the profile's)")
  parser.add_argument("--uni-seeds", type=int, help="seeds per uni-modal run (default: --seeds or the profile's)")
  parser.add_argument("--algos", help="comma list: train and analyse only these algorithms' runs (ddpg,naf)")
  parser.add_argument("--report-only", action="store_true", help="only rewrite REPORT.md from the JSON files")
  parser.add_argument(
    "--retrain-stale", action="store_true", help="delete and train again the cached runs whose configuration changed"
  )
  args = parser.parse_args(argv)
  if args.jobs is not None and args.jobs < 1:
    raise SystemExit("--jobs must be >= 1")
  try:
    algos = args.algos.split(",") if args.algos else None
    profile = common.narrow(common.PROFILES[args.profile], args.seeds, algos, args.uni_seeds)
  except ValueError as e:
    raise SystemExit(f"run_all: {e}")
  results = common.results_dir(args.results)
  t0, status = time.time(), {}
  if not args.report_only:
    try:
      common.ensure_runs(profile, results, jobs=args.jobs, retrain_stale=args.retrain_stale)
    except ValueError as e:
      raise SystemExit(f"run_all: {e}")
    except RuntimeError as e:  # the experiments that need the failed runs fail below; the others run
      common.log(str(e))
      status[0] = {"ok": False, "wall_s": time.time() - t0, "error": str(e)}
    for number, stem, _ in EXPERIMENTS:
      if args.only and number not in args.only:
        continue
      common.log(f"experiment {number}: {stem}")
      status[number] = run_experiment(stem, profile, results)
      if status[number]["ok"]:
        record_time(results, stem, status[number]["wall_s"])
      common.log(
        f"experiment {number} {'done' if status[number]['ok'] else 'FAILED'} in {status[number]['wall_s']:.0f} s"
      )
  report(profile, results, status, time.time() - t0)
  common.log(f"all done in {time.time() - t0:.0f} s")
  return 0 if all(s["ok"] for s in status.values()) else 1


if __name__ == "__main__":
  sys.exit(main())
