"""Experiment 3 (Fig. 4): policy performance under random sensor failure, on the training and
the testing circuit, for the naive multimodal policy, standard Dropout, Sensor Dropout and
Sensor Dropout with the auxiliary loss.

A random failure keeps one of the 2^M - 1 = 7 non-empty sensor subsets working, uniformly
(SensorFailure(mode="random")); failed sensors read zeros and the policy's mask drops and
rescales their blocks, as in the paper. Its expected score is computed exactly as the mean
over the 7 subsets of the all-subsets sweep (the same seeded episodes for every subset).
Normalized reward = that score / the full-sensor score of the SD policy on the training
circuit, so the testing-circuit bars also show what is lost in transfer.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots  # noqa: E402

STEM = "03_sensor_failure"
TITLE = "Experiment 3 (Fig. 4): random sensor failure"


def random_failure(cells: dict) -> dict:
  """Expected score under a uniformly random working subset: mean over subsets (clean).

  Returns:
    {'mean', 'std' (over seeds), 'seed_values'}.
  """
  per_seed = np.mean([c["seed_means"] for c in cells["clean"].values()], axis=0)  # (K,)
  return {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)), "seed_values": per_seed.tolist()}


def normalized(table: dict, algo: str) -> dict:
  """{run: {role: normalized score (mean, std over seeds)}} against the SD full-sensor training score."""
  ref = table[common.multi_name(algo, "sd")]["training"]["full"]
  out = {}
  for name, by_role in table.items():
    out[name] = {}
    for role in common.ROLES:
      values = [common.ratio(v, ref) for v in by_role[role]["random"]["seed_values"]]
      out[name][role] = common.stats(values)
  return out


def claims_for(algo: str, table: dict, norm: dict) -> list:
  """Orderings of the expected random-failure scores (the normalization by a positive reference
  keeps the order, so the verdict does not need one)."""
  raw = lambda v, role: table[common.multi_name(algo, v)][role]["random"]["mean"]
  shown = lambda v, role: (
    f"{common.LABELS[v]} {common.fmt(raw(v, role), digits=1)} "
    f"({common.fmt(norm[common.multi_name(algo, v)][role]['mean'])} normalized)"
  )
  present = [v for v in ("none", "dropout", "sd") if common.multi_name(algo, v) in table]
  names = {"none": "naive", "dropout": "Dropout", "sd": "SD"}
  out = []
  for role in common.ROLES:
    scores = [raw(v, role) for v in present]
    out.append(
      common.claim(
        f"{algo.upper()}, {role} circuit: under random failure {' > '.join(names[v] for v in reversed(present))}",
        "Fig. 4 (bars, qualitative)",
        "expected score: " + ", ".join(shown(v, role) for v in present),
        all(a < b for a, b in zip(scores, scores[1:])),
      )
    )
  if common.multi_name(algo, "sd-aux") in table:
    out.append(
      common.claim(
        f"{algo.upper()}: the auxiliary loss transfers better to the testing circuit",
        "Fig. 4 (SD+aux bar above SD on testing)",
        f"expected score on testing: {shown('sd-aux', 'testing')} vs {shown('sd', 'testing')}",
        raw("sd-aux", "testing") > raw("sd", "testing"),
      )
    )
  return out


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 3: random sensor failure (Fig. 4)."""
  common.ensure_runs(profile, results)
  tables, norms, claims, panels, rows = {}, {}, [], [], []
  for algo in common.algos(profile):
    names = common.group_runs(profile, algo)
    sweeps = {role: common.sweep(profile, results, names, role) for role in common.ROLES}
    tables[algo] = {
      n: {
        role: {
          "random": random_failure(sweeps[role][n]),
          "full": sweeps[role][n]["clean"][common.FULL_SUBSET]["score"]["mean"],
        }
        for role in common.ROLES
      }
      for n in names
    }
    norms[algo] = normalized(tables[algo], algo)
    claims += claims_for(algo, tables[algo], norms[algo])
    panels.append(
      {
        "title": algo.upper(),
        "groups": [f"{r} ({profile.track(r)})" for r in common.ROLES],
        "series": [
          {
            "label": common.LABELS[common.variant_of(n)],
            "values": [norms[algo][n][r]["mean"] for r in common.ROLES],
            "errs": [norms[algo][n][r]["std"] for r in common.ROLES],
          }
          for n in names
        ],
      }
    )
    for n in names:
      t = tables[algo][n]
      rows.append(
        [algo.upper(), common.LABELS[common.variant_of(n)]]
        + [common.fmt(norms[algo][n][r]["mean"], norms[algo][n][r]["std"]) for r in common.ROLES]
        + [
          f"{common.fmt(t[r]['random']['mean'], digits=1)} / {common.fmt(t[r]['full'], digits=1)}" for r in common.ROLES
        ]
      )
  png = plots.bar_panels(os.path.join(results, f"{STEM}.png"), panels, "normalized reward", TITLE)
  body = (
    "Normalized reward = expected score with a uniformly random working sensor subset / full-sensor score of "
    "the SD policy on the training circuit (mean ± std over seeds).\n\n"
  )
  body += common.md_table(
    ["algo", "policy"]
    + [f"normalized, {r}" for r in common.ROLES]
    + [f"score random / full, {r}" for r in common.ROLES],
    rows,
  )
  return common.finish(results, STEM, 3, TITLE, profile, body, claims, [png], scores=tables, normalized=norms)


if __name__ == "__main__":
  sys.exit(common.cli(main))
