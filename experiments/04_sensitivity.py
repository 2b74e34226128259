"""Experiment 4 (Table 2): the sensitivity metric between (physical, laser) and camera,
without and with Sensor Dropout, for NAF and DDPG, on the training and testing circuits.

The paper's metric (section 5.2):

    T^1_2 = 1/M sum_i |grad_{S~(1)} mu(S~ | theta) at S_i| / |grad_{S~(2)} mu(S~ | theta) at S_i|

over M states S_i, with S~(1) = the (physical, laser) blocks and S~(2) = the camera block of
the fused state S~ (the features after extraction, all sensors on, so alpha = 1), mu the
policy's 2-D action, and |.| the Frobenius norm of the Jacobian (2 x K). The states are
every live state of the scripted reference episodes of the circuit (the same for every
policy). As in the paper, the SD policy of this table drops only the two blocks
(run `<algo>-multi-sd2`: physical+laser, camera or all on); profiles without it use the
uniform SD run. A per-dimension variant (RMS gradient per feature) is reported beside it,
since the camera block is wider (512 vs 62 features).
"""

from __future__ import annotations

import os
import sys

import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, stats, probes  # noqa: E402

STEM = "04_sensitivity"
TITLE = "Experiment 4 (Table 2): sensitivity metric, (physical, laser) vs camera"
PAPER = {"naf": {"none": (1.651, 1.722), "sd": (1.284, 1.086)}, "ddpg": {"none": (1.458, 1.468), "sd": (1.168, 1.171)}}


def sensitivity(norms: np.ndarray, widths: tuple) -> tuple:
  """(T^1_2, per-dimension ratio) from per-state block norms (N, 3) of physical, laser, camera."""
  g1 = np.sqrt(norms[:, 0] ** 2 + norms[:, 1] ** 2)
  g2 = norms[:, 2]
  ok = g2 > 0
  frob = float(np.mean(g1[ok] / g2[ok])) if np.any(ok) else float("nan")
  per_dim = g1 / np.sqrt(widths[0] + widths[1]), g2 / np.sqrt(widths[2])
  rms = float(np.mean(per_dim[0][ok] / per_dim[1][ok])) if np.any(ok) else float("nan")
  return frob, rms


def sd_run(profile: common.Profile, algo: str) -> str:
  two = common.multi_name(algo, "sd2")
  return two if common.has_run(profile, two) else common.multi_name(algo, "sd")


def measure(profile: common.Profile, results: str, name: str) -> dict:
  """{role: {'metric': stats over seeds, 'per_dim': stats}} of one run."""
  out = {}
  for role in common.ROLES:
    obs, _ = probes.flat_states(probes.profile_reference(profile, role))
    values, per_dim = [], []
    for policy in common.load_run(results, name):
      widths = probes.arch_agent(policy).feature_widths
      t, rms = sensitivity(probes.block_gradient_norms(policy, obs), widths)
      values.append(t)
      per_dim.append(rms)
    out[role] = {"metric": common.stats(values), "per_dim": common.stats(per_dim), "states": int(len(obs["physical"]))}
  return out


def closer_to_one(sd, none) -> float:
  """|log IQM(none)| - |log IQM(sd)| of two per-seed metric matrices: positive when SD's metric is
  nearer 1.0; NaN unless both IQMs are positive."""
  a, b = stats.iqm(sd), stats.iqm(none)
  return float(abs(np.log(b)) - abs(np.log(a))) if a > 0 and b > 0 else float("nan")


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 4: sensitivity metric (Table 2)."""
  common.ensure_runs(profile, results)
  table, claims, rows, panels = {}, [], [], []
  for algo in common.algos(profile):
    runs = {"none": common.multi_name(algo, "none"), "sd": sd_run(profile, algo)}
    table[algo] = {v: dict(run=n, **measure(profile, results, n)) for v, n in runs.items()}
    for v, n in runs.items():
      m = table[algo][v]
      rows.append(
        [algo.upper(), common.LABELS[common.variant_of(n)]]
        + [common.fmt(m[r]["metric"]["mean"], m[r]["metric"]["std"], 3) for r in common.ROLES]
        + [common.fmt(m[r]["per_dim"]["mean"], m[r]["per_dim"]["std"], 3) for r in common.ROLES]
        + [" / ".join(f"{x:.3f}" for x in PAPER[algo][v])]
      )
    for i, role in enumerate(common.ROLES):
      sd, none = (common.finite_per_seed(table[algo][v][role]["metric"]["values"]) for v in ("sd", "none"))
      text = f"{algo.upper()}, {role} circuit: with SD the metric moves toward 1.0"
      paper = f"{PAPER[algo]['none'][i]:.3f} -> {PAPER[algo]['sd'][i]:.3f}"
      if sd is None or none is None:
        claims.append(common.claim(text, paper, "no finite metric", None, list(runs.values())))
        continue
      est, word = common.judge(profile, closer_to_one, sd, none)
      ours = (
        f"IQM over seeds {common.iqm_text(profile, none, 3)} -> {common.iqm_text(profile, sd, 3)}; "
        f"|log| nearer 1 by {est.text(3)}"
      )
      claims.append(common.claim(text, paper, ours, word, list(runs.values())))
    panels.append(
      {
        "title": algo.upper(),
        "groups": [f"{r} ({profile.track(r)})" for r in common.ROLES],
        "series": [
          {
            "label": common.LABELS[v],
            **common.bars(
              profile, [common.finite_per_seed(table[algo][v][r]["metric"]["values"]) for r in common.ROLES]
            ),
          }
          for v in ("none", "sd")
        ],
      }
    )
  png = plots.bar_panels(
    os.path.join(results, f"{STEM}.png"), panels, "T = |grad (phys, laser)| / |grad camera|", TITLE
  )
  body = (
    "T = mean over the reference states of |d mu / d S~(physical, laser)| / |d mu / d S~(camera)| "
    "(Frobenius norms of the Jacobian w.r.t. the fused feature blocks), mean ± std over seeds. "
    "'per dim' divides each norm by the square root of the block's width first.\n\n"
  )
  body += common.md_table(
    ["algo", "policy"]
    + [f"T, {r}" for r in common.ROLES]
    + [f"per dim, {r}" for r in common.ROLES]
    + ["paper (training / testing)"],
    rows,
  )
  return common.finish(results, STEM, 4, TITLE, profile, body, claims, [png], paper=PAPER, results=table)


if __name__ == "__main__":
  sys.exit(common.cli(main))
