"""Experiment 7 (Fig. 7): the full sub-policy analysis, the remaining performance of each of the
sensor configurations relative to the SD policy with all sensors, on both circuits.

From the same all-subsets sweeps as experiment 3: for each multimodal policy (naive,
standard Dropout, SD, SD+aux) and each working subset, mean score / mean full-sensor
score of the SD policy on the same circuit (the paper's x-axis).
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots  # noqa: E402

STEM = "07_sub_policies"
TITLE = "Experiment 7 (Fig. 7): remaining performance of each sub-policy"
NO_CAMERA = ("physical", "laser", "physical+laser")


def remaining(cells: dict, ref: float) -> dict:
  """{subset: mean score / ref} (NaN unless ref > 0)."""
  return {subset: common.ratio(c["score"]["mean"], ref) for subset, c in cells["clean"].items()}


def claims_for(algo: str, role: str, cells: dict, ref: float) -> list:
  """Claims on the raw scores (dividing by a positive reference keeps every order)."""
  score = {common.variant_of(n): {s: c["score"]["mean"] for s, c in by["clean"].items()} for n, by in cells.items()}
  no_camera = {v: float(np.mean([r[s] for s in NO_CAMERA])) for v, r in score.items()}
  show = lambda x: f"{common.fmt(x, digits=1)} ({common.fmt(common.ratio(x, ref))})"
  out = []
  others = [v for v in ("none", "dropout") if v in score]
  if "sd" in score and others:
    out.append(
      common.claim(
        f"{algo.upper()}, {role}: without the camera, SD sub-policies keep more of the performance than "
        f"{' and '.join(common.LABELS[v] for v in others)}",
        "Fig. 7 (qualitative)",
        "mean score over physical, laser, physical+laser (remaining): "
        + ", ".join(f"{common.LABELS[v]} {show(x)}" for v, x in no_camera.items()),
        all(no_camera["sd"] > no_camera[v] for v in others),
      )
    )
  if "sd" in score and "none" in score:
    a, b = score["sd"]["physical"], score["none"]["physical"]
    out.append(
      common.claim(
        f"{algo.upper()}, {role}: the SD policy still drives with the physical sensor only "
        "(better than the naive policy)",
        "Fig. 7 (qualitative)",
        f"score, physical only: SD {show(a)}, naive {show(b)}",
        a > b,
      )
    )
  full = {v: r[common.FULL_SUBSET] for v, r in score.items()}
  if "none" in full:
    # A naive policy that hardly drives (under 1% of the best full-sensor score) is no baseline:
    # every ratio over it is huge and says only that it failed.
    text = (
      f"{algo.upper()}, {role}: the regularization does not degrade the full-sensor policy "
      "(>= 90% of the naive one's score)"
    )
    if full["none"] <= 0.01 * max(full.values()):
      out.append(
        common.claim(
          text,
          "Fig. 7 (qualitative)",
          f"naive full-sensor score {show(full['none'])}, under 1% of the best: no baseline",
          None,
        )
      )
    else:
      rel = {v: full[v] / full["none"] for v in ("dropout", "sd") if v in full}
      out.append(
        common.claim(
          text,
          "Fig. 7 (qualitative)",
          ", ".join(f"{common.LABELS[v]} {common.fmt(r)}" for v, r in rel.items()),
          all(r >= 0.9 for r in rel.values()),
        )
      )
  return out


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 7: sub-policy analysis (Fig. 7)."""
  common.ensure_runs(profile, results)
  table, claims, panels, body_parts = {}, [], [], []
  for algo in common.algos(profile):
    names = common.group_runs(profile, algo)
    table[algo] = {}
    for role in common.ROLES:
      cells = common.sweep(profile, results, names, role)
      ref = cells[common.multi_name(algo, "sd")]["clean"][common.FULL_SUBSET]["score"]["mean"]
      table[algo][role] = {n: remaining(cells[n], ref) for n in names}
      claims += claims_for(algo, role, {n: cells[n] for n in names}, ref)
      panels.append(
        {
          "title": f"{algo.upper()} {role} ({profile.track(role)})",
          "groups": common.CONFIGS,
          "series": [
            {"label": common.LABELS[common.variant_of(n)], "values": [table[algo][role][n][s] for s in common.CONFIGS]}
            for n in names
          ],
        }
      )
      rows = [
        [common.LABELS[common.variant_of(n)]] + [common.fmt(table[algo][role][n][s]) for s in common.CONFIGS]
        for n in names
      ]
      body_parts.append(
        f"**{algo.upper()}, {role} circuit** (reference: SD full-sensor score "
        f"{common.fmt(ref, digits=1)})\n\n" + common.md_table(["policy"] + common.CONFIGS, rows)
      )
  png = plots.bar_panels(os.path.join(results, f"{STEM}.png"), panels, "score / SD full-sensor score", TITLE)
  body = (
    "Remaining performance = mean score with only the listed sensors working / SD policy's full-sensor "
    "score on the same circuit.\n\n" + "\n\n".join(body_parts)
  )
  return common.finish(results, STEM, 7, TITLE, profile, body, claims, [png], remaining=table)


if __name__ == "__main__":
  sys.exit(common.cli(main))
