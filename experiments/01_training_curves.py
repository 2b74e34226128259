"""Experiment 1 (Fig. 3): training curves of NAF and DDPG for the uni-modal policies and the
multimodal ones without and with Sensor Dropout, from each run's metrics.csv.

The curve is the training episode return (mean over envs of each env's last finished
episode), mean and spread over seeds at each logging step. 'Convergence' is compared by
the mean of that curve over training (area under the curve); 'final' is its last point.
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
from experiments import common, plots  # noqa: E402
from mjx_racer.training import run_folder  # noqa: E402

STEM = "01_training_curves"
TITLE = "Experiment 1 (Fig. 3): training curves"


def curve(rows: list, column: str = "episode_return") -> dict:
  """{'steps', 'mean', 'std'} over seeds at each logged env_steps (NaN rows ignored)."""
  steps = sorted({r["env_steps"] for r in rows})
  by_step = [[r[column] for r in rows if r["env_steps"] == s and np.isfinite(r[column])] for s in steps]
  mean = [float(np.mean(v)) if v else float("nan") for v in by_step]
  std = [float(np.std(v)) if v else float("nan") for v in by_step]
  return {"steps": steps, "mean": mean, "std": std}


def summary(c: dict) -> dict:
  """Final point and area under the curve (mean of the finite points)."""
  finite = [m for m in c["mean"] if np.isfinite(m)]
  final = finite[-1] if finite else float("nan")
  last_std = next((s for m, s in zip(reversed(c["mean"]), reversed(c["std"])) if np.isfinite(m)), float("nan"))
  return {"final": final, "final_std": last_std, "auc": float(np.mean(finite)) if finite else float("nan")}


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


def claims_for(stats: dict, profile: common.Profile) -> list:
  out = []
  cam, multi = stats.get("ddpg-camera"), [stats.get(common.multi_name("ddpg", v)) for v in ("none", "sd")]
  if cam and all(multi):
    holds = cam["auc"] < min(m["auc"] for m in multi)
    out.append(
      common.claim(
        "DDPG: the camera-only policy converges more slowly than the multimodal ones",
        "Fig. 3b (qualitative)",
        f"mean return over training: camera {common.fmt(cam['auc'])}, multi w/o SD "
        f"{common.fmt(multi[0]['auc'])}, multi w/ SD {common.fmt(multi[1]['auc'])}",
        holds,
      )
    )
  for algo in common.algos(profile):
    none, sd = stats.get(common.multi_name(algo, "none")), stats.get(common.multi_name(algo, "sd"))
    if not (none and sd):
      continue
    if algo == "naf":
      out.append(
        common.claim(
          "NAF: Sensor Dropout speeds up convergence",
          "Fig. 3a (qualitative)",
          f"mean return over training: w/ SD {common.fmt(sd['auc'])} vs w/o SD {common.fmt(none['auc'])}",
          sd["auc"] > none["auc"],
        )
      )
    out.append(
      common.claim(
        f"{algo.upper()}: the final return with SD is slightly lower than without",
        "Fig. 3 (qualitative)",
        f"final return: w/ SD {common.fmt(sd['final'])} vs w/o SD {common.fmt(none['final'])}",
        sd["final"] < none["final"],
      )
    )
  return out


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 1: training curves (Fig. 3) from the runs' metrics.csv."""
  specs = common.run_specs(profile)
  common.ensure_runs(profile, results)
  metrics = {name: common.read_metrics(results, name) for name in specs}
  curves = {name: curve(rows) for name, rows in metrics.items()}
  stats = {name: summary(c) for name, c in curves.items()}
  panels = []
  for algo in sorted({s.algo for s in specs.values()}, reverse=True):  # NAF first, as in the paper
    series = [
      {"label": label(s), "x": curves[n]["steps"], "y": curves[n]["mean"], "err": curves[n]["std"]}
      for n, s in specs.items()
      if s.algo == algo
    ]
    panels.append({"title": algo.upper(), "series": series})
  png = plots.line_panels(
    os.path.join(results, f"{STEM}.png"), panels, "env steps per seed", "training episode return", TITLE
  )
  rows = [
    [n, label(specs[n]), common.fmt(stats[n]["final"], stats[n]["final_std"]), common.fmt(stats[n]["auc"])]
    for n in specs
  ]
  headers = ["run", "policy", "final return (mean ± std over seeds)", "mean return over training"]
  evals = {name: evaluations(rows) for name, rows in metrics.items()}
  body = (
    common.md_table(headers, rows) + "\n\n### Deterministic evaluations during training\n\n" + evaluation_table(evals)
  )
  return common.finish(
    results,
    STEM,
    1,
    TITLE,
    profile,
    body,
    claims_for(stats, profile),
    [png],
    curves=curves,
    summary=stats,
    evaluations=evals,
  )


if __name__ == "__main__":
  sys.exit(common.cli(main))
