"""Experiment 1 (Fig. 3): training curves of NAF and DDPG for the uni-modal policies and the
multimodal ones without and with Sensor Dropout, from each run's metrics.csv.

The curve is the training episode return (mean over envs of each env's last finished
episode), mean and spread over seeds at each logging step. 'Convergence' is compared by
the mean of that curve over training (area under the curve); 'final' is its last point.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots  # noqa: E402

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


def label(spec: common.RunSpec) -> str:
    return spec.sensors[0] if spec.variant == "uni" else f"multi {common.LABELS[spec.variant]}"


def claims_for(stats: dict, profile: common.Profile) -> list:
    out = []
    cam, multi = stats.get("ddpg-camera"), [stats.get(common.multi_name("ddpg", v)) for v in ("none", "sd")]
    if cam and all(multi):
        holds = cam["auc"] < min(m["auc"] for m in multi)
        out.append(common.claim("DDPG: the camera-only policy converges more slowly than the multimodal ones",
                                "Fig. 3b (qualitative)",
                                f"mean return over training: camera {common.fmt(cam['auc'])}, multi w/o SD "
                                f"{common.fmt(multi[0]['auc'])}, multi w/ SD {common.fmt(multi[1]['auc'])}", holds))
    for algo in common.algos(profile):
        none, sd = stats.get(common.multi_name(algo, "none")), stats.get(common.multi_name(algo, "sd"))
        if not (none and sd):
            continue
        if algo == "naf":
            out.append(common.claim("NAF: Sensor Dropout speeds up convergence", "Fig. 3a (qualitative)",
                                    f"mean return over training: w/ SD {common.fmt(sd['auc'])} vs w/o SD "
                                    f"{common.fmt(none['auc'])}", sd["auc"] > none["auc"]))
        out.append(common.claim(f"{algo.upper()}: the final return with SD is slightly lower than without",
                                "Fig. 3 (qualitative)",
                                f"final return: w/ SD {common.fmt(sd['final'])} vs w/o SD {common.fmt(none['final'])}",
                                sd["final"] < none["final"]))
    return out


def main(profile: common.Profile, results: str) -> dict:
    """Experiment 1: training curves (Fig. 3) from the runs' metrics.csv."""
    specs = common.run_specs(profile)
    common.ensure_runs(profile, results)
    curves = {name: curve(common.read_metrics(results, name)) for name in specs}
    stats = {name: summary(c) for name, c in curves.items()}
    panels = []
    for algo in sorted({s.algo for s in specs.values()}, reverse=True):  # NAF first, as in the paper
        series = [{"label": label(s), "x": curves[n]["steps"], "y": curves[n]["mean"], "err": curves[n]["std"]}
                  for n, s in specs.items() if s.algo == algo]
        panels.append({"title": algo.upper(), "series": series})
    png = plots.line_panels(os.path.join(results, f"{STEM}.png"), panels, "env steps per seed",
                            "training episode return", TITLE)
    rows = [[n, label(specs[n]), common.fmt(stats[n]["final"], stats[n]["final_std"]), common.fmt(stats[n]["auc"])]
            for n in specs]
    headers = ["run", "policy", "final return (mean ± std over seeds)", "mean return over training"]
    body = common.md_table(headers, rows)
    return common.finish(results, STEM, 1, TITLE, profile, body, claims_for(stats, profile), [png], curves=curves,
                         summary=stats)


if __name__ == "__main__":
    sys.exit(common.cli(main))
