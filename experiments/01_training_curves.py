"""Experiment 1 (Fig. 3): training curves of NAF and DDPG for the uni-modal policies and the
multimodal ones without and with Sensor Dropout, from each run's metrics.csv.

The curve is the training episode return (mean over envs of each env's last finished
episode): at each logging step its IQM over seeds, with a 95% stratified bootstrap band.
'Convergence' is compared by each seed's mean return over training (area under the curve);
'final' is each seed's last point; the claims compare their IQMs over seeds.
A second table lists each seed's deterministic evaluations (the `eval_*` columns): the best
one (ranked as `best.npz` ranks them: most laps, then return), the last one, and how many had an
episode that lapped.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, competence, plots, stats  # noqa: E402
from mjx_racer.training import run_folder  # noqa: E402

STEM = "01_training_curves"
TITLE = "Experiment 1 (Fig. 3): training curves"


def seed_matrix(rows: list, column: str = "episode_return") -> dict:
  """{'steps': logged env_steps, 'values': (seeds, steps) array, NaN where a seed logged none}."""
  steps = sorted({r["env_steps"] for r in rows})
  seeds = sorted({int(r["seed"]) for r in rows})
  values = np.full((len(seeds), len(steps)), np.nan)
  col, row = {s: j for j, s in enumerate(steps)}, {s: i for i, s in enumerate(seeds)}
  for r in rows:
    values[row[int(r["seed"])], col[r["env_steps"]]] = r[column]
  return {"steps": steps, "values": values}


def curve(profile: common.Profile, rows: list, column: str = "episode_return") -> dict:
  """{'steps', 'iqm', 'low', 'high'}: at each logged env_steps the IQM over seeds and its 95%
  stratified bootstrap interval (one rliable call over every step; NaN at steps where a seed
  logged no finite value)."""
  m = seed_matrix(rows, column)
  values, n = m["values"], len(m["steps"])
  iqm, low, high = (np.full(n, np.nan) for _ in range(3))
  ok = np.all(np.isfinite(values), axis=0) if values.size else np.zeros(n, bool)
  if ok.any():
    est = stats.curve_intervals(values[:, ok], reps=profile.bootstrap_reps, seed=profile.eval_seed)
    iqm[ok], low[ok], high[ok] = est
  return {
    "steps": m["steps"],
    "iqm": iqm.tolist(),
    "low": low.tolist(),
    "high": high.tolist(),
    "seeds": values.tolist(),
  }


def summary(c: dict) -> dict:
  """Per seed: the final logged return and the mean over training (area under the curve), as
  (seeds, 1) matrices for the claims, beside their IQMs."""
  values = np.asarray(c["seeds"], np.float64)
  final = np.array([row[np.isfinite(row)][-1] if np.isfinite(row).any() else np.nan for row in values])
  auc = np.array([np.mean(row[np.isfinite(row)]) if np.isfinite(row).any() else np.nan for row in values])
  return {"final": final.tolist(), "auc": auc.tolist()}


EVAL_COLUMNS = (
  ("env_steps", "env_steps"),
  ("return", "eval_return"),
  ("progress", "eval_progress"),
  ("laps", "eval_laps"),
  ("lap_time", "eval_lap_time"),
)


def _eval_point(row: dict) -> dict:
  return {key: float(row[column]) for key, column in EVAL_COLUMNS}


def evaluations(rows: list) -> dict:
  """Per seed (str), the run's deterministic evaluations: {'count', 'lapping', 'best', 'last'}.

  'best' (run_folder.eval_rank: the one best.npz holds) and 'last' are {'env_steps', 'return', 'progress',
  'laps', 'lap_time'}, with laps the mean over the evaluation's episodes; 'lapping' counts the
  evaluations in which at least one episode lapped. Seeds without an evaluation are left out.
  """
  out = {}
  for seed in sorted({int(r["seed"]) for r in rows}):
    ev = [r for r in rows if int(r["seed"]) == seed and np.isfinite(r["eval_return"])]
    if not ev:
      continue
    best = max(ev, key=run_folder.eval_rank)  # the first of equals, as best.npz keeps it
    out[str(seed)] = {
      "count": len(ev),
      "lapping": int(sum(r["eval_laps"] > 0 for r in ev)),
      "best": _eval_point(best),
      "last": _eval_point(ev[-1]),
    }
  return out


def _eval_cell(point: dict, steps: bool) -> str:
  text = f"{point['progress']:,.0f}"
  if point["laps"] > 0:
    text += f" ({point['laps']:.3g} laps/ep)"
  return text + (f" at {point['env_steps'] / 1000:g}k" if steps else "")


def evaluation_table(evals: dict) -> str:
  """Markdown: per run, each seed's best and last evaluation and its lapping evaluations."""
  rows = []
  for name, by_seed in evals.items():
    seeds = list(by_seed.values())
    if not seeds:
      rows.append([name, "no evaluation", "", ""])
      continue
    rows.append(
      [
        name,
        ", ".join(_eval_cell(s["best"], True) for s in seeds),
        ", ".join(_eval_cell(s["last"], False) for s in seeds),
        ", ".join(f"{s['lapping']}/{s['count']}" for s in seeds),
      ]
    )
  seeds = [s for by_seed in evals.values() for s in by_seed.values()]
  note = (
    f"Over all runs: the best evaluation has a lapping episode in {sum(s['best']['laps'] > 0 for s in seeds)} "
    f"of {len(seeds)} seeds, the last in {sum(s['last']['laps'] > 0 for s in seeds)}. The other experiments use "
    "each seed's last checkpoint."
    if seeds
    else "This profile's runs do not evaluate during training."
  )
  headers = [
    "run",
    "best evaluation per seed: mean progress in m (mean laps per episode)",
    "last evaluation per seed",
    "evaluations with a lapping episode, per seed",
  ]
  return common.md_table(headers, rows) + "\n\n" + note


def label(spec: common.RunSpec) -> str:
  return spec.sensors[0] if spec.variant == "uni" else f"multi {common.LABELS[spec.variant]}"


def claims_for(summaries: dict, profile: common.Profile) -> list:
  """Claims on per-seed areas under the curve and final returns, IQM differences over seeds."""
  out = []
  get = lambda name, key: common.finite_per_seed(summaries[name][key]) if name in summaries else None
  show = lambda m: common.iqm_text(profile, m)
  cam = get("ddpg-camera", "auc")
  multi = {v: get(common.multi_name("ddpg", v), "auc") for v in ("none", "sd")}
  if cam is not None and all(m is not None for m in multi.values()):
    judged = {v: common.difference(profile, cam, m, direction=-1) for v, m in multi.items()}
    out.append(
      common.claim(
        "DDPG: the camera-only policy converges more slowly than the multimodal ones",
        "Fig. 3b (qualitative)",
        f"IQM over seeds of the mean return over training: camera {show(cam)}, multi w/o SD "
        f"{show(multi['none'])}, multi w/ SD {show(multi['sd'])}; camera minus multi "
        + ", ".join(f"{common.LABELS[v]} {e.text()}" for v, (e, _) in judged.items()),
        stats.all_of(w for _, w in judged.values()),
        ["ddpg-camera"] + [common.multi_name("ddpg", v) for v in multi],
      )
    )
  for algo in common.algos(profile):
    none_auc, sd_auc = (get(common.multi_name(algo, v), "auc") for v in ("none", "sd"))
    if none_auc is None or sd_auc is None:
      continue
    if algo == "naf":
      est, word = common.difference(profile, sd_auc, none_auc)
      out.append(
        common.claim(
          "NAF: Sensor Dropout speeds up convergence",
          "Fig. 3a (qualitative)",
          f"IQM of the mean return over training: w/ SD {show(sd_auc)} vs w/o SD {show(none_auc)}; "
          f"difference {est.text()}",
          word,
          [common.multi_name(algo, v) for v in ("none", "sd")],
        )
      )
    none_fin, sd_fin = (get(common.multi_name(algo, v), "final") for v in ("none", "sd"))
    est, word = common.difference(profile, sd_fin, none_fin, direction=-1)
    out.append(
      common.claim(
        f"{algo.upper()}: the final return with SD is slightly lower than without",
        "Fig. 3 (qualitative)",
        f"IQM final return: w/ SD {show(sd_fin)} vs w/o SD {show(none_fin)}; difference {est.text()}",
        word,
        [common.multi_name(algo, v) for v in ("none", "sd")],
      )
    )
  return out


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 1: training curves (Fig. 3) from the runs' metrics.csv."""
  specs = common.run_specs(profile)
  common.ensure_runs(profile, results)
  metrics = {name: common.read_metrics(results, name) for name in specs}
  curves = {name: curve(profile, rows) for name, rows in metrics.items()}
  summaries = {name: summary(c) for name, c in curves.items()}
  panels = []
  for algo in sorted({s.algo for s in specs.values()}, reverse=True):  # NAF first, as in the paper
    series = [
      {
        "label": label(s),
        "x": curves[n]["steps"],
        "y": curves[n]["iqm"],
        "low": curves[n]["low"],
        "high": curves[n]["high"],
      }
      for n, s in specs.items()
      if s.algo == algo
    ]
    panels.append({"title": algo.upper(), "series": series})
  png = plots.line_panels(
    os.path.join(results, f"{STEM}.png"), panels, "env steps per seed", "training episode return", TITLE
  )

  def iqm(values):
    m = common.finite_per_seed(values)
    return "n/a" if m is None else common.iqm_text(profile, m)

  rows = [[n, label(specs[n]), iqm(summaries[n]["final"]), iqm(summaries[n]["auc"])] for n in specs]
  headers = ["run", "policy", "final return (IQM over seeds [95% interval])", "mean return over training (IQM)"]
  evals = {name: evaluations(rows) for name, rows in metrics.items()}
  comp = competence.measure(profile, results)
  body = (
    "### Competence check: do the last checkpoints drive?\n\n"
    + competence.caption(profile, comp)
    + "\n\n"
    + competence.table(comp)
    + "\n\n### Training curves\n\n"
    + common.md_table(headers, rows)
    + "\n\n### Deterministic evaluations during training\n\n"
    + evaluation_table(evals)
  )
  return common.finish(
    results,
    STEM,
    1,
    TITLE,
    profile,
    body,
    claims_for(summaries, profile),
    [png],
    curves=curves,
    summary=summaries,
    evaluations=evals,
    competence=comp,
  )


if __name__ == "__main__":
  sys.exit(common.cli(main))
