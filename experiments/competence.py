"""The competence check: does each run's last checkpoint (the one experiments 2-8 use) drive?

Per run, seed, circuit (the profile's every circuit, the transfer one included) and sensor subset, the number of held-out evaluation episodes (the
profile's seeded starts) that drove at least one lap, from the same cached sweeps as
experiments 2, 3 and 7. A run *drives* when, with all its sensors on the training circuit, at
least DRIVES of all its episodes (seeds x starts) lap. A claim that uses a run that does not
drive is marked as such in the report and not counted.
"""

from __future__ import annotations

from typing import Dict, Sequence

from experiments import common

DRIVES = 0.5
"""Share of a run's full-sensor training-circuit episodes that must lap for the run to drive."""


def _sweep_groups(profile: common.Profile) -> list:
  """Run names in the groups the experiments sweep together (one architecture per group): each
  algorithm's multimodal group, then every other run alone."""
  groups = [common.group_runs(profile, algo) for algo in common.algos(profile)]
  grouped = {n for g in groups for n in g}
  return [g for g in groups if g] + [[n] for n in common.run_specs(profile) if n not in grouped]


def measure(profile: common.Profile, results: str) -> Dict[str, dict]:
  """{run: {'episodes': starts per seed, 'lapped': {role: {subset: [per seed]}}, 'drives': bool}}."""
  out = {}
  for names in _sweep_groups(profile):
    for role in profile.circuits():
      table = common.sweep(profile, results, names, role)
      for name in names:
        run = out.setdefault(name, {"episodes": profile.eval_episodes, "lapped": {}})
        run["lapped"][role] = {subset: cell["lapped"] for subset, cell in table[name]["clean"].items()}
  for name, run in out.items():
    full = run["lapped"]["training"][_full_subset(run["lapped"]["training"])]
    run["drives"] = bool(sum(full) >= DRIVES * run["episodes"] * len(full))
  return out


def caption(profile: common.Profile, comp: Dict[str, dict]) -> str:
  """What the table counts, the rule for driving, and how many runs drive (Experiment 1 and the report)."""
  return (
    f"Per run, circuit and seed, how many of the {profile.eval_episodes} held-out starts lap (at least one lap in "
    f"{profile.eval_max_steps} steps) with the last checkpoint, the one experiments 2-8 use: with all its sensors "
    "and, for the multimodal runs, with each sensor subset (the others read zeros). A run drives when at least "
    f"{DRIVES:.0%} of its all-sensor training-circuit episodes lap. {sum(r['drives'] for r in comp.values())} of "
    f"{len(comp)} runs drive; the claims that compare a run that does not are marked and not counted."
  )


def _full_subset(cells: dict) -> str:
  """The subset with every sensor of the run: the longest name (uni-modal runs have one)."""
  return max(cells, key=lambda s: len(s.split("+")))


def table(comp: Dict[str, dict]) -> str:
  """Markdown: per run and circuit, the lapping starts of each seed with each sensor subset."""
  subsets = list(common.CONFIGS)
  rows = []
  for name, run in comp.items():
    for role, cells in run["lapped"].items():
      full = _full_subset(cells)
      row = [name, role, "yes" if run["drives"] else "**no**", _seeds(cells[full], run["episodes"])]
      row += [_seeds(cells[s], run["episodes"]) if s in cells and s != full else "" for s in subsets[:-1]]
      rows.append(row)
  headers = ["run", "circuit", "drives", "all its sensors"] + subsets[:-1]
  return common.md_table(headers, rows)


def _seeds(lapped: Sequence[int], episodes: int) -> str:
  return ", ".join(str(x) for x in lapped) + f" of {episodes}"


def failing_runs(claim: dict, comp: Dict[str, dict]) -> list:
  """The runs a claim uses that do not drive (none when the check did not run)."""
  return [n for n in claim.get("runs", ()) if n in comp and not comp[n]["drives"]]
