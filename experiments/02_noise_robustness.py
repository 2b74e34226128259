"""Experiment 2 (Table 1): uni-modal policies with a meta-controller against the multimodal
policy with Sensor Dropout, without and with Gaussian sensor noise.

Meta-controller (section 5.2, after the meta-policy baseline): per seed, an MLP takes the
processed states (last hidden layers) of the three trained uni-modal policies and outputs
a 3-way softmax; it is trained (jitted Adam, seeds vmapped) with
meta_controller.meta_controller_loss ('xent': cross-entropy against the uni-modal policy whose
own critic rates its action highest) on the states of the scripted reference episodes of
the training circuit. At test time the car follows the argmax policy. Both policies
drive the same seeded episodes (same starts, same noise draws), all sensors working;
the noisy level adds N(0, sigma^2) to every sensor (profile.noise, in each sensor's units).
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, plots, probes, stats  # noqa: E402

STEM = "02_noise_robustness"
TITLE = "Experiment 2 (Table 1): noise robustness, uni-modal + meta-controller vs multimodal with SD"
PAPER = {
  "meta": {"clean": "1.51 ± 0.57", "noisy": "0.73 ± 0.40", "drop": 51.7},
  "sd": {"clean": "2.54 ± 0.08", "noisy": "2.29 ± 0.60", "drop": 9.8},
}


def train_meta(profile: common.Profile, uni_seeds: list, obs: dict) -> tuple:
  """(meta, params stacked over seeds, losses (K, updates), choice fractions (K, 3)); one
  meta-controller per seed of the uni-modal runs (K of them)."""
  k_seeds = min(len(seeds) for seeds in uni_seeds)
  inputs = [probes.meta_inputs([seeds[k] for seeds in uni_seeds], obs) for k in range(k_seeds)]
  states = jnp.asarray(np.stack([h for h, _, _ in inputs]))  # (K, N, 3H)
  q = jnp.asarray(np.stack([q for _, q, _ in inputs]))  # (K, N, 3)
  widths = [uni_seeds[i][0].config.agent.hidden for i in range(len(uni_seeds))]
  meta, fit = probes.make_meta_training(widths, max(widths), profile.meta_updates, profile.meta_batch)
  keys = jax.random.split(jax.random.PRNGKey(profile.eval_seed + 1), k_seeds)
  params, losses = jax.jit(jax.vmap(fit))(keys, states, q)
  splits = np.cumsum(widths)[:-1]
  choice = jax.vmap(lambda p, s: jnp.argmax(meta.apply(p, jnp.split(s, splits, -1)), -1))(params, states)
  fractions = np.stack([np.mean(np.asarray(choice) == i, axis=1) for i in range(len(widths))], -1)
  best = np.stack([np.mean(np.argmax(np.asarray(q), -1) == i, axis=1) for i in range(len(widths))], -1)
  return meta, params, np.asarray(losses), fractions, best


def drop_percent(clean, noisy) -> float:
  """100 (IQM(clean) - IQM(noisy)) / IQM(clean) of two score matrices; NaN unless IQM(clean) > 0."""
  c = stats.iqm(clean)
  return 100.0 * (c - stats.iqm(noisy)) / c if c > 0 else float("nan")


def compare(profile: common.Profile, results: str, algo: str) -> dict:
  uni_seeds = [common.load_run(results, f"{algo}-{s}") for s in common.SENSORS]
  obs, _ = probes.flat_states(probes.profile_reference(profile, "training"))
  meta, params, losses, fractions, best = train_meta(profile, uni_seeds, obs)
  levels = {k: common_noise(profile, v) for k, v in common.noise_levels(profile).items()}
  meta_out = probes.sweep_meta(
    uni_seeds,
    meta,
    params,
    profile.track("training"),
    profile.eval_episodes,
    profile.eval_max_steps,
    levels,
    profile.eval_seed,
  )
  cells = common.sweep(profile, results, common.group_runs(profile, algo), "training")[common.multi_name(algo, "sd")]
  rows = {
    "meta": {
      lv: common.summarize({k: meta_out[lv][k] for k in ("score", "laps", "progress", "off_track")}) for lv in levels
    },
    "sd": {lv: cells[lv][common.FULL_SUBSET] for lv in levels},
  }
  for r in rows.values():
    r["drop"] = drop_percent(r["clean"]["scores"], r["noisy"]["scores"])
  return dict(
    rows=rows,
    meta_loss_first=losses[:, :10].mean(),
    meta_loss_last=losses[:, -10:].mean(),
    meta_choice=fractions.tolist(),
    best_by_q=best.tolist(),
    states=int(obs["physical"].shape[0]),
  )


def common_noise(profile: common.Profile, level) -> dict:
  """{sensor: sigma} of a noise level (0 = every sensor clean)."""
  return {s: float(level.get(s, 0.0)) if isinstance(level, dict) else float(level) for s in common.SENSORS}


def claims_for(profile: common.Profile, algo: str, rows: dict) -> list:
  """The SD policy against uni-modal + meta-controller: IQM score differences, clean and noisy, and
  the difference of their drops under noise, each with its 95% interval."""
  meta, sd = rows["meta"], rows["sd"]
  runs = [f"{algo}-{s}" for s in common.SENSORS] + [common.multi_name(algo, "sd")]
  m = lambda r, lv: np.asarray(r[lv]["scores"], np.float64)
  higher = {lv: common.difference(profile, m(sd, lv), m(meta, lv)) for lv in ("clean", "noisy")}
  iqm = lambda r, lv: common.iqm_text(profile, m(r, lv))
  drop_gap, drop_word = common.judge(
    profile,
    lambda mc, mn, sc, sn: drop_percent(mc, mn) - drop_percent(sc, sn),
    *(m(r, lv) for r in (meta, sd) for lv in ("clean", "noisy")),
  )
  return [
    common.claim(
      f"{algo.upper()}: the multimodal SD policy scores higher than uni-modal + meta-controller, "
      "without and with noise",
      "2.54 vs 1.51 (clean), 2.29 vs 0.73 (noisy), x1e4",
      "; ".join(
        f"{lv}: IQM {iqm(sd, lv)} vs {iqm(meta, lv)}, difference {higher[lv][0].text(1)}" for lv in ("clean", "noisy")
      ),
      stats.all_of(w for _, w in higher.values()),
      runs,
    ),
    common.claim(
      f"{algo.upper()}: noise costs the SD policy a much smaller share of its score",
      "drop 9.8% (SD) vs 51.7% (meta)",
      f"drop {common.fmt(sd['drop'], digits=1, unit='%')} (SD) vs "
      f"{common.fmt(meta['drop'], digits=1, unit='%')} (meta); meta minus SD {drop_gap.text(1)} points",
      drop_word,
      runs,
    ),
  ]


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 2: noise robustness (Table 1)."""
  common.ensure_runs(profile, results)
  algos = [a for a in profile.uni_algos if common.has_run(profile, common.multi_name(a, "sd"))]
  per_algo, claims, table, panels = {}, [], [], []
  for algo in algos:
    per_algo[algo] = compare(profile, results, algo)
    rows = per_algo[algo]["rows"]
    claims += claims_for(profile, algo, rows)
    for key, name in (("meta", "uni-modal + meta-controller"), ("sd", "multimodal w/ SD")):
      r = rows[key]
      table.append(
        [
          algo.upper(),
          name,
          common.iqm_text(profile, r["clean"]["scores"]),
          common.iqm_text(profile, r["noisy"]["scores"]),
          common.fmt(r["drop"], digits=1, unit="%"),
          f"{PAPER[key]['clean']} / {PAPER[key]['noisy']} / {PAPER[key]['drop']}%",
        ]
      )
    panels.append(
      {
        "title": algo.upper(),
        "groups": ["w/o noise", "w/ noise"],
        "series": [
          {
            "label": lbl,
            **common.bars(profile, [rows[k][lv]["scores"] for lv in ("clean", "noisy")]),
          }
          for k, lbl in (("meta", "uni + meta"), ("sd", "multi w/ SD"))
        ],
      }
    )
  png = plots.bar_panels(os.path.join(results, f"{STEM}.png"), panels, "IQM episode score", TITLE)
  noise = ", ".join(f"{s} sigma {v:g}" for s, v in profile.noise)
  body = (
    f"Noise: {noise} (physical in its raw units, laser in m, camera in 0-255 steps). Scores are the IQM "
    "[95% stratified bootstrap interval] of the episode "
    f"returns over {profile.eval_episodes} episodes x the runs' seeds (the meta-controller: one per seed of "
    f"the uni-modal runs) of at most "
    f"{profile.eval_max_steps} steps on the training circuit; the paper's are x1e4 over TORCS laps.\n\n"
  )
  body += common.md_table(["algo", "policy", "w/o noise", "w/ noise", "drop", "paper (w/o / w/ / drop)"], table)
  for algo, d in per_algo.items():
    body += (
      f"\n\n{algo.upper()} meta-controller: {d['states']} training states, loss "
      f"{d['meta_loss_first']:.3f} -> {d['meta_loss_last']:.3f}; share of states where it picks "
      f"physical / laser / camera (mean over seeds): "
      f"{' / '.join(f'{x:.2f}' for x in np.mean(d['meta_choice'], 0))} "
      f"(the critics' argmax: {' / '.join(f'{x:.2f}' for x in np.mean(d['best_by_q'], 0))})."
    )
  return common.finish(
    results, STEM, 2, TITLE, profile, body, claims, [png], paper=PAPER, noise=dict(profile.noise), results=per_algo
  )


if __name__ == "__main__":
  sys.exit(common.cli(main))
