"""Experiment 3 (Fig. 4): policy performance under random sensor failure, on the training and
the testing circuit, for the naive multimodal policy, standard Dropout, Sensor Dropout and
Sensor Dropout with the auxiliary loss.

A random failure keeps one of the 2^M - 1 = 7 non-empty sensor subsets working, uniformly
(SensorFailure(mode="random")); failed sensors read zeros and the policy's mask drops and
rescales their blocks, as in the paper. Its expected score is computed exactly, per seeded
episode, as the mean over the 7 subsets of the all-subsets sweep (the same episodes for every
subset). Normalized reward = the IQM of that score / the IQM full-sensor score of the SD
policy on the training circuit, so the testing-circuit bars also show what is lost in transfer.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, stats  # noqa: E402

STEM = "03_sensor_failure"
TITLE = "Experiment 3 (Fig. 4): random sensor failure"


def random_failure(cells: dict) -> np.ndarray:
  """The (seeds, episodes) matrix of the expected score under a uniformly random working subset:
  per seeded episode, the mean over the 7 subsets (clean)."""
  return common.cell_scores(list(cells["clean"].values()))


def normalized(profile: common.Profile, table: dict, algo: str) -> dict:
  """{run: {role: stats.Estimate of IQM(random failure) / IQM(SD full-sensor, training)}}."""
  ref = table[common.multi_name(algo, "sd")]["training"]["full"]
  return {
    name: {
      role: common.judge(profile, stats.ratio_of_iqms, by_role[role]["random"], ref)[0] for role in profile.circuits()
    }
    for name, by_role in table.items()
  }


def claims_for(profile: common.Profile, algo: str, table: dict) -> list:
  """Orderings of the expected random-failure scores, each pair judged by the interval of its IQM
  difference (the normalization by a positive reference keeps the order, so it needs none)."""
  random = lambda v, role: table[common.multi_name(algo, v)][role]["random"]
  shown = lambda v, role: f"{common.LABELS[v]} {common.iqm_text(profile, random(v, role))}"
  present = [v for v in ("none", "dropout", "sd") if common.multi_name(algo, v) in table]
  names = {"none": "naive", "dropout": "Dropout", "sd": "SD"}
  out = []
  for role in profile.circuits():
    pairs = [common.difference(profile, random(b, role), random(a, role)) for a, b in zip(present, present[1:])]
    diffs = ", ".join(
      f"{names[b]} - {names[a]} {e.text(1)}" for (a, b), (e, _) in zip(zip(present, present[1:]), pairs)
    )
    out.append(
      common.claim(
        f"{algo.upper()}, {role} circuit: under random failure {' > '.join(names[v] for v in reversed(present))}",
        "Fig. 4 (bars, qualitative)",
        "IQM expected score: " + ", ".join(shown(v, role) for v in present) + f"; {diffs}",
        stats.all_of(w for _, w in pairs) if pairs else None,
        [common.multi_name(algo, v) for v in present],
      )
    )
  if common.multi_name(algo, "sd-aux") in table:
    est, word = common.difference(profile, random("sd-aux", "testing"), random("sd", "testing"))
    out.append(
      common.claim(
        f"{algo.upper()}: the auxiliary loss transfers better to the testing circuit",
        "Fig. 4 (SD+aux bar above SD on testing)",
        f"IQM expected score on testing: {shown('sd-aux', 'testing')} vs {shown('sd', 'testing')}; "
        f"difference {est.text(1)}",
        word,
        [common.multi_name(algo, v) for v in ("sd-aux", "sd")],
      )
    )
  return out


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 3: random sensor failure (Fig. 4)."""
  common.ensure_runs(profile, results)
  tables, norms, claims, panels, rows = {}, {}, [], [], []
  for algo in common.algos(profile):
    names = common.group_runs(profile, algo)
    sweeps = {role: common.sweep(profile, results, names, role) for role in profile.circuits()}
    tables[algo] = {
      n: {
        role: {
          "random": random_failure(sweeps[role][n]),
          "full": np.asarray(sweeps[role][n]["clean"][common.FULL_SUBSET]["scores"], np.float64),
        }
        for role in profile.circuits()
      }
      for n in names
    }
    norms[algo] = normalized(profile, tables[algo], algo)
    claims += claims_for(profile, algo, tables[algo])
    panels.append(
      {
        "title": algo.upper(),
        "groups": [f"{r} ({profile.track(r)})" for r in profile.circuits()],
        "series": [
          {
            "label": common.LABELS[common.variant_of(n)],
            "values": [norms[algo][n][r].point for r in profile.circuits()],
            "low": [norms[algo][n][r].low for r in profile.circuits()],
            "high": [norms[algo][n][r].high for r in profile.circuits()],
          }
          for n in names
        ],
      }
    )
    for n in names:
      t = tables[algo][n]
      rows.append(
        [algo.upper(), common.LABELS[common.variant_of(n)]]
        + [norms[algo][n][r].text() for r in profile.circuits()]
        + [f"{stats.iqm(t[r]['random']):.1f} / {stats.iqm(t[r]['full']):.1f}" for r in profile.circuits()]
      )
  png = plots.bar_panels(os.path.join(results, f"{STEM}.png"), panels, "normalized reward", TITLE)
  body = (
    "Normalized reward = IQM expected score with a uniformly random working sensor subset / full-sensor IQM "
    "score of the SD policy on the training circuit, IQMs over seeds and episodes, with the ratio's 95% "
    "stratified bootstrap interval.\n\n"
  )
  body += common.md_table(
    ["algo", "policy"]
    + [f"normalized, {r}" for r in profile.circuits()]
    + [f"IQM score random / full, {r}" for r in profile.circuits()],
    rows,
  )
  scores = {
    a: {n: {r: {k: stats.iqm(m) for k, m in c.items()} for r, c in t.items()} for n, t in x.items()}
    for a, x in tables.items()
  }
  normalized_json = {a: {n: {r: vars(e) for r, e in t.items()} for n, t in x.items()} for a, x in norms.items()}
  return common.finish(
    results, STEM, 3, TITLE, profile, body, claims, [png], iqm_scores=scores, normalized=normalized_json
  )


if __name__ == "__main__":
  sys.exit(common.cli(main))
