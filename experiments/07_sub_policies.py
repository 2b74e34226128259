"""Experiment 7 (Fig. 7): the full sub-policy analysis, the remaining performance of each of the
sensor configurations relative to the SD policy with all sensors, on both circuits.

From the same all-subsets sweeps as experiment 3: for each multimodal policy (naive,
standard Dropout, SD, SD+aux) and each working subset, IQM score / IQM full-sensor score of
the SD policy on the same circuit (the paper's x-axis), with 95% stratified bootstrap intervals.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, stats  # noqa: E402

STEM = "07_sub_policies"
TITLE = "Experiment 7 (Fig. 7): remaining performance of each sub-policy"
NO_CAMERA = ("physical", "laser", "physical+laser")


def remaining(profile: common.Profile, cells: dict, ref: list) -> dict:
  """{subset: stats.Estimate of IQM(score) / IQM(ref)}: ref the SD policy's full-sensor score
  matrix on the same circuit (NaN unless its IQM is positive); one bootstrap for every subset."""
  subsets = list(cells["clean"])
  stack = np.stack([np.asarray(cells["clean"][s]["scores"], np.float64) for s in subsets], axis=-1)
  ests = stats.ratios_to(stack, ref, reps=profile.bootstrap_reps, seed=profile.eval_seed)
  return dict(zip(subsets, ests))


def claims_for(profile: common.Profile, algo: str, role: str, cells: dict) -> list:
  """Claims on the score matrices of the same seeded episodes (dividing by a positive reference
  keeps every order, so they need none)."""
  by = {common.variant_of(n): c["clean"] for n, c in cells.items()}
  scores = lambda v, subset: np.asarray(by[v][subset]["scores"], np.float64)
  iqm = lambda m: common.iqm_text(profile, m)
  out = []
  others = [v for v in ("none", "dropout") if v in by]
  if "sd" in by and others:
    no_camera = {v: common.cell_scores([by[v][s] for s in NO_CAMERA]) for v in by}
    judged = {v: common.difference(profile, no_camera["sd"], no_camera[v]) for v in others}
    out.append(
      common.claim(
        f"{algo.upper()}, {role}: without the camera, SD sub-policies keep more of the performance than "
        f"{' and '.join(common.LABELS[v] for v in others)}",
        "Fig. 7 (qualitative)",
        "IQM of the score averaged over physical, laser, physical+laser: "
        + ", ".join(f"{common.LABELS[v]} {iqm(m)}" for v, m in no_camera.items())
        + "; SD minus "
        + ", ".join(f"{common.LABELS[v]} {e.text(1)}" for v, (e, _) in judged.items()),
        stats.all_of(w for _, w in judged.values()),
        [common.multi_name(algo, v) for v in ["sd"] + others],
      )
    )
  if "sd" in by and "none" in by:
    a, b = scores("sd", "physical"), scores("none", "physical")
    est, word = common.difference(profile, a, b)
    out.append(
      common.claim(
        f"{algo.upper()}, {role}: the SD policy still drives with the physical sensor only "
        "(better than the naive policy)",
        "Fig. 7 (qualitative)",
        f"IQM score, physical only: SD {iqm(a)}, naive {iqm(b)}; difference {est.text(1)}",
        word,
        [common.multi_name(algo, v) for v in ("sd", "none")],
      )
    )
  if "none" in by:
    out.append(_no_degradation(profile, algo, role, {v: scores(v, common.FULL_SUBSET) for v in by}))
  return out


def _no_degradation(profile: common.Profile, algo: str, role: str, full: dict) -> dict:
  """The regularized policies keep at least 90% of the naive one's full-sensor IQM (the interval
  of the ratio above 0.9). A naive policy that hardly drives (under 1% of the best IQM) is no
  baseline: every ratio over it is huge and says only that it failed."""
  text = (
    f"{algo.upper()}, {role}: the regularization does not degrade the full-sensor policy "
    "(>= 90% of the naive one's score)"
  )
  runs = [common.multi_name(algo, v) for v in full]
  naive = stats.iqm(full["none"])
  if naive <= 0.01 * max(stats.iqm(m) for m in full.values()):
    note = f"naive full-sensor IQM {naive:.1f}, under 1% of the best: no baseline"
    return common.claim(text, "Fig. 7 (qualitative)", note, None, runs)
  judged = {
    v: common.judge(profile, stats.ratio_of_iqms, full[v], full["none"], no_effect=0.9)
    for v in ("dropout", "sd")
    if v in full
  }
  ours = "IQM ratio to the naive policy: " + ", ".join(f"{common.LABELS[v]} {e.text()}" for v, (e, _) in judged.items())
  return common.claim(text, "Fig. 7 (qualitative)", ours, stats.all_of(w for _, w in judged.values()), runs)


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 7: sub-policy analysis (Fig. 7)."""
  common.ensure_runs(profile, results)
  table, claims, panels, body_parts = {}, [], [], []
  for algo in common.algos(profile):
    names = common.group_runs(profile, algo)
    table[algo] = {}
    for role in profile.circuits():
      cells = common.sweep(profile, results, names, role)
      ref = cells[common.multi_name(algo, "sd")]["clean"][common.FULL_SUBSET]["scores"]
      table[algo][role] = {n: remaining(profile, cells[n], ref) for n in names}
      claims += claims_for(profile, algo, role, {n: cells[n] for n in names})
      panels.append(
        {
          "title": f"{algo.upper()} {role} ({profile.track(role)})",
          "groups": common.CONFIGS,
          "series": [
            {
              "label": common.LABELS[common.variant_of(n)],
              **{
                key: [getattr(table[algo][role][n][s], attr) for s in common.CONFIGS]
                for key, attr in (("values", "point"), ("low", "low"), ("high", "high"))
              },
            }
            for n in names
          ],
        }
      )
      rows = [
        [common.LABELS[common.variant_of(n)]] + [table[algo][role][n][s].text() for s in common.CONFIGS] for n in names
      ]
      body_parts.append(
        f"**{algo.upper()}, {role} circuit** (reference: SD full-sensor IQM score "
        f"{common.iqm_text(profile, ref)})\n\n" + common.md_table(["policy"] + common.CONFIGS, rows)
      )
  png = plots.bar_panels(os.path.join(results, f"{STEM}.png"), panels, "score / SD full-sensor score", TITLE)
  body = (
    "Remaining performance = IQM score (over seeds and episodes) with only the listed sensors working / the "
    "SD policy's full-sensor IQM score on the same circuit, with its 95% stratified bootstrap interval.\n\n"
    + "\n\n".join(body_parts)
  )
  remaining_json = {
    a: {r: {n: {s: vars(e) for s, e in by.items()} for n, by in t.items()} for r, t in x.items()}
    for a, x in table.items()
  }
  return common.finish(results, STEM, 7, TITLE, profile, body, claims, [png], remaining=remaining_json)


if __name__ == "__main__":
  sys.exit(common.cli(main))
