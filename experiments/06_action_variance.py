"""Experiment 6 (Fig. 6, Table 5): variance of the actions of the sub-policies of each
multimodal policy, steering and acceleration.

Along the fixed episode of experiment 5 (reference episode 0 of the training circuit) every
one of the 7 sensor configurations gives an action; the variance across the 7 actions is
averaged over the episode's states (mean ± std over seeds). The figure shows the steering
of each sub-policy along the episode (seed 0).
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, probes  # noqa: E402

STEM = "06_action_variance"
TITLE = "Experiment 6 (Fig. 6, Table 5): action variance across sub-policies"
PAPER = {
  "naf": {"none": (0.1177, 0.4559), "sd": (0.0819, 0.0472), "sd-aux": (0.0135, 0.0186)},
  "ddpg": {"none": (0.3329, 0.5714), "sd": (0.0302, 0.0427), "sd-aux": (0.0290, 0.0143)},
}
VARIANTS = ("none", "dropout", "sd", "sd-aux")
ACTIONS = ("steering", "acceleration")
CONFIGS = common.CONFIGS


def action_variance(actions: np.ndarray) -> np.ndarray:
  """(2,) mean over states of the variance across sub-policies; actions (N configs, T, 2)."""
  return np.var(actions, axis=0).mean(axis=0)


def paper_cell(algo: str, v: str) -> str:
  return " / ".join(f"{x:.4f}" for x in PAPER[algo][v]) if v in PAPER[algo] else "-"


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 6: action variance across sub-policies (Fig. 6, Table 5)."""
  common.ensure_runs(profile, results)
  obs = probes.fixed_episode(profile)
  table, claims, rows, panels = {}, [], [], []
  for algo in common.algos(profile):
    table[algo] = {}
    for v, name in common.variant_runs(profile, algo, VARIANTS):
      actions = [probes.sub_policy_outputs(p, obs)[0] for p in common.load_run(results, name)]  # (7, T, 2) each
      per_seed, first = [action_variance(a) for a in actions], actions[0]
      table[algo][v] = {a: common.stats([s[i] for s in per_seed]) for i, a in enumerate(ACTIONS)}
      rows.append(
        [algo.upper(), common.LABELS[v]]
        + [common.fmt(table[algo][v][a]["mean"], table[algo][v][a]["std"], 4) for a in ACTIONS]
        + [paper_cell(algo, v)]
      )
      t = np.arange(first.shape[1])
      panels.append(
        {
          "title": f"{algo.upper()} {common.LABELS[v]}",
          "series": [{"label": c, "x": t, "y": first[j, :, 0]} for j, c in enumerate(CONFIGS)],
        }
      )
    for a_i, action in enumerate(ACTIONS):
      var = {v: table[algo][v][action]["values"] for v in table[algo]}
      for a, b in (("none", "sd"), ("sd", "sd-aux")):
        if a in var and b in var:
          claims.append(
            common.per_seed_claim(
              profile,
              f"{algo.upper()}: {action} varies less across sub-policies {common.LABELS[b]} than {common.LABELS[a]}",
              f"{PAPER[algo][a][a_i]:.4f} -> {PAPER[algo][b][a_i]:.4f}",
              var[a],
              var[b],
              [common.multi_name(algo, v) for v in (a, b)],
              digits=4,
            )
          )
  png = plots.line_panels(
    os.path.join(results, f"{STEM}.png"), panels, "step of the fixed episode", "steering of each sub-policy", TITLE
  )
  body = (
    f"Variance across the 7 sub-policies' actions, averaged over the {obs['physical'].shape[0]} states of the "
    "fixed episode (actions in [-1, 1]).\n\n"
  )
  body += common.md_table(["algo", "policy", "steering", "acceleration", "paper steering / acceleration"], rows)
  return common.finish(results, STEM, 6, TITLE, profile, body, claims, [png], paper=PAPER, results=table)


if __name__ == "__main__":
  sys.exit(common.cli(main))
