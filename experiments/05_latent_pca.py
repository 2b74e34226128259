"""Experiment 5 (Fig. 5, Table 4): PCA of the last hidden layer of the policy network over all
sensor configurations along a fixed episode, without SD, with SD, with SD and the auxiliary loss.

The fixed episode is reference episode 0 of the training circuit (scripted driver, seeded
start; the same states for every policy). At each of its T states the last hidden layer
is taken for every one of the 7 sensor configurations (the sub-policies), and PCA runs on
the 7T points together: the table gives the share of variance of the first three
principal components (mean ± std over seeds); the figure is the 2-D embedding of seed 0,
blue for configurations that see the camera, red for those that do not.
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, probes  # noqa: E402

STEM = "05_latent_pca"
TITLE = "Experiment 5 (Fig. 5, Table 4): PCA of the last hidden layer over sensor configurations"
PAPER = {
  "naf": {"none": (94.9, 4.1, 0.6), "sd": (82.0, 12.3, 3.1), "sd-aux": (58.9, 25.2, 5.3)},
  "ddpg": {"none": (93.4, 3.1, 1.6), "sd": (59.2, 20.7, 6.2), "sd-aux": (47.4, 21.9, 6.1)},
}
VARIANTS = ("none", "sd", "sd-aux")
CONFIGS = common.CONFIGS


def pca(points: np.ndarray, k: int = 3) -> tuple:
  """(share of variance of the first k PCs in % (k,), 2-D projection (N, 2)); NaN shares when flat."""
  x = points - points.mean(0)
  _, s, vt = np.linalg.svd(x, full_matrices=False)
  var = s**2
  total = var.sum()
  shares = 100.0 * var[:k] / total if total > 0 else np.full(k, np.nan)
  shares = np.pad(shares, (0, k - len(shares)), constant_values=0.0)
  return shares, x @ vt[:2].T if vt.shape[0] >= 2 else np.zeros((len(x), 2))


def embedding_points(proj: np.ndarray, steps: int) -> list:
  """Scatter series per configuration: blue shades with the camera, red shades without."""
  blues = [(31, 119, 180), (23, 190, 207), (65, 65, 200), (120, 160, 255)]
  reds = [(214, 39, 40), (255, 127, 14), (180, 60, 120)]
  points = []
  for j, name in enumerate(CONFIGS):
    color = blues.pop(0) if "camera" in name else reds.pop(0)
    part = proj[j * steps : (j + 1) * steps]
    points.append({"label": name, "x": part[:, 0], "y": part[:, 1], "color": color})
  return points


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 5: latent PCA (Fig. 5, Table 4)."""
  common.ensure_runs(profile, results)
  obs = probes.fixed_episode(profile)
  steps = int(obs["physical"].shape[0])
  table, panels, claims, rows = {}, [], [], []
  for algo in common.algos(profile):
    table[algo] = {}
    for v, name in common.variant_runs(profile, algo, VARIANTS):
      hidden = [probes.sub_policy_outputs(p, obs)[1] for p in common.load_run(results, name)]  # (7, T, H) each
      fits = [pca(h.reshape(-1, h.shape[-1])) for h in hidden]
      table[algo][v] = {f"pc{i + 1}": common.stats([s[i] for s, _ in fits]) for i in range(3)}
      panels.append({"title": f"{algo.upper()} {common.LABELS[v]}", "points": embedding_points(fits[0][1], steps)})
      rows.append(
        [algo.upper(), common.LABELS[v]]
        + [common.fmt(table[algo][v][f"pc{i + 1}"]["mean"], table[algo][v][f"pc{i + 1}"]["std"], 1) for i in range(3)]
        + [" / ".join(f"{x:.1f}" for x in PAPER[algo][v])]
      )
    pc1 = {v: table[algo][v]["pc1"]["values"] for v in table[algo]}
    for a, b in (("none", "sd"), ("sd", "sd-aux")):
      if a in pc1 and b in pc1:
        claims.append(
          common.per_seed_claim(
            profile,
            f"{algo.upper()}: the first PC holds less of the variance {common.LABELS[b]} than {common.LABELS[a]}",
            f"{PAPER[algo][a][0]:.1f}% -> {PAPER[algo][b][0]:.1f}%",
            pc1[a],
            pc1[b],
            [common.multi_name(algo, v) for v in (a, b)],
            digits=1,
          )
        )
  png = plots.scatter_panels(os.path.join(results, f"{STEM}.png"), panels, "PC 1", "PC 2", TITLE)
  body = (
    f"Fixed episode: reference episode 0 of `{profile.track('training')}`, {steps} states x 7 sensor "
    "configurations. Share of variance in % of the first three principal components.\n\n"
  )
  body += common.md_table(["algo", "policy", "PC1 %", "PC2 %", "PC3 %", "paper PC1 / PC2 / PC3"], rows)
  return common.finish(results, STEM, 5, TITLE, profile, body, claims, [png], paper=PAPER, results=table, states=steps)


if __name__ == "__main__":
  sys.exit(common.cli(main))
