"""Shared pieces of the experiments (host code): budget profiles, the run cache, pooled
evaluation sweeps, and the JSON / Markdown writers.

    profile = PROFILES["quick"]
    ensure_runs(profile, results)                    # trains what results/runs/ lacks
    seeds = load_run(results, "ddpg-multi-sd")       # one Policy per seed
    table = sweep(profile, results, group_runs(profile, "ddpg"), "training")

Runs are named `<algo>-<sensor>` (uni-modal) and `<algo>-multi-<variant>`; every
experiment reuses the same trained runs. A run is trained again only when its
config.json differs from what the profile asks for, and resumed when its checkpoint
is older than the last chunk.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from experiments import stats as intervals
from mjx_racer.training import checkpoint, config as config_lib, loop, presets, run_folder
from mjx_racer.evaluation import sweep as ev
from mjx_racer.learn import sensor_dropout
from mjx_racer.sim.spec import SENSORS
from mjx_racer.evaluation.policy import Policy, load_policy
from mjx_racer.sim.track import load_track

FULL_SUBSET = "+".join(SENSORS)
CODE_DIR = "_code"
"""results/runs/_code/<run>.json: the commits of the code that started or resumed each run."""
"""Name of the full-sensor configuration."""
ROLES = ("training", "testing")
"""The two circuits of the paper, by role."""
TRANSFER = "transfer"
"""Beyond the paper: the role of a circuit that no run trains on (experiments 3 and 7)."""
CONFIGS = [ev.subset_name(m, SENSORS) for m in sensor_dropout.dropping_configs(len(SENSORS))]
"""Names of the 7 sensor configurations (sub-policies) in sensor_dropout's table order."""
RESULTS_ENV = "MJX_RACER_RESULTS"
"""Environment variable naming the results folder (default `results`)."""
TWO_BLOCK_PROBS = (0.0, 0.0, 1 / 3, 1 / 3, 0.0, 0.0, 1 / 3)
"""Sensor Dropout over two blocks only (Table 2): physical+laser, camera, or all on."""
VARIANTS = {
  "none": dict(dropout="none"),
  "dropout": dict(dropout="standard"),
  "sd": dict(dropout="sensor"),
  "sd-aux": dict(dropout="sensor"),  # aux_weight comes from the profile
  "sd2": dict(dropout="sensor", dropout_probs=TWO_BLOCK_PROBS),
}
LABELS = {"none": "w/o SD", "dropout": "Dropout", "sd": "w/ SD", "sd-aux": "w/ SD+aux", "sd2": "w/ SD (2 blocks)"}


@dataclasses.dataclass(frozen=True)
class Profile:
  """Budgets of one pass over the experiments."""

  name: str
  """'quick' or 'full'."""
  tracks: tuple
  """(("training", track), ("testing", track), optionally (TRANSFER, track)): the circuits by role."""
  preset: str
  """config preset the training runs start from."""
  train: tuple
  """TrainConfig overrides as (field, value) pairs, applied to every run."""
  seeds: int
  """K seeds per run (vmapped in one jit)."""
  uni_algos: tuple
  """Algorithms that get the three uni-modal runs."""
  multi_variants: tuple
  """(algo, (variant, ...)) pairs of multimodal runs; variants are keys of VARIANTS."""
  aux_weight: float
  """lambda of the auxiliary loss of the sd-aux runs."""
  eval_episodes: int
  """Evaluation episodes per seed, sensor subset and noise level."""
  eval_max_steps: int
  """Control steps of an evaluation episode."""
  noise: tuple
  """(sensor, sigma) pairs of the 'mild' Gaussian noise of Table 1, in each sensor's units."""
  reference_episodes: int
  """Episodes of the scripted reference driver per circuit (states of experiments 2, 4-8)."""
  reference_steps: int
  """Control steps per reference episode."""
  meta_updates: int
  """Adam steps of the meta-controller."""
  meta_batch: int
  """Minibatch of the meta-controller."""
  jobs: int
  """Training processes run side by side (compilation is mostly single-threaded)."""
  eval_seed: int = 0
  """PRNG seed of the evaluation episodes (paired across every sweep)."""
  naf_preset: Optional[str] = None
  """config preset of the NAF runs (None: `preset`)."""
  narrowed: str = ""
  """What `narrow` changed ('' for the profile as shipped), shown beside the profile's name."""
  bootstrap_reps: int = intervals.REPS
  """Bootstrap replications of every interval of the claims (experiments/stats.py)."""
  uni_seeds: Optional[int] = None
  """K seeds of each uni-modal run (None: `seeds`): the baselines, which no claim compares with
  one another, may have fewer seeds than the multimodal runs."""

  def __post_init__(self):
    if self.seeds < 1 or (self.uni_seeds is not None and self.uni_seeds < 1):
      raise ValueError(f"seeds and uni_seeds must be >= 1, got {self.seeds} and {self.uni_seeds}")

  def seeds_of(self, spec: "RunSpec") -> int:
    """The seeds of one run: `uni_seeds` for a uni-modal run, `seeds` for the others."""
    return self.uni_seeds if spec.variant == "uni" and self.uni_seeds is not None else self.seeds

  def track(self, role: str) -> str:
    return dict(self.tracks)[role]

  def circuits(self) -> tuple:
    """The roles of the profile's circuits: ROLES, then TRANSFER when it has that circuit."""
    return tuple(role for role in ROLES + (TRANSFER,) if role in dict(self.tracks))


QUICK = Profile(
  name="quick",
  tracks=(("training", "tiny"), ("testing", "tiny"), (TRANSFER, "tiny")),
  preset="smoke",
  train=(
    ("track", "tiny"),
    ("num_envs", 4),
    ("chunk_steps", 25),
    ("steps", 400),
    ("max_steps", 100),
    ("eval_max_steps", 100),
    ("warmup_steps", 100),
    ("buffer_capacity", 400),
    ("log_every", 100),
    ("eval_every", 0),
    ("checkpoint_every", 400),
    ("batch_size", 8),
    ("hidden", 32),
    ("actor_lr", 1e-4),
    ("updates_per_step", 1),
  ),
  seeds=2,
  uni_seeds=1,
  uni_algos=("ddpg",),
  multi_variants=(("ddpg", ("none", "dropout", "sd", "sd-aux")), ("naf", ("none", "sd"))),
  aux_weight=0.1,
  eval_episodes=2,
  eval_max_steps=50,
  noise=(("physical", 0.1), ("laser", 1.0), ("camera", 20.0)),
  reference_episodes=3,
  reference_steps=80,
  meta_updates=100,
  meta_batch=32,
  jobs=2,
  bootstrap_reps=500,
)
"""Tiny budgets: one tiny track for both roles, a few hundred env steps. Its numbers mean nothing."""

FULL = Profile(
  name="full",
  tracks=(("training", "training"), ("testing", "testing"), (TRANSFER, "transfer")),
  preset="cpu-default",
  naf_preset="cpu-naf",
  train=(("track", "training"),),
  seeds=5,
  uni_algos=("ddpg", "naf"),
  multi_variants=tuple((algo, ("none", "dropout", "sd", "sd-aux", "sd2")) for algo in ("ddpg", "naf")),
  aux_weight=0.1,
  eval_episodes=8,
  eval_max_steps=2500,
  noise=(("physical", 0.1), ("laser", 1.0), ("camera", 20.0)),
  reference_episodes=6,
  reference_steps=400,
  meta_updates=3000,
  meta_batch=64,
  jobs=1,
)
"""The training / testing / transfer circuits, cpu-default budgets, 5 seeds per run (hours on a 2-core
CPU: docs/experiments.md). One run trains at a time: a 5-seed camera run holds about 10 GB and keeps
both cores busy."""

TEST = dataclasses.replace(
  QUICK,
  name="test",
  eval_episodes=1,
  eval_max_steps=20,
  reference_episodes=2,
  reference_steps=40,
  meta_updates=20,
  meta_batch=16,
)
"""The quick profile's 9 runs with shorter analyses (1 evaluation episode of 20 steps, 2 reference
episodes of 40 steps, 20 meta-controller updates): what tests/test_experiments.py runs end to end,
every experiment, claim and figure included, with a fraction of the quick profile's episode time."""

PROFILES = {"quick": QUICK, "full": FULL, "test": TEST}
TINY_PROFILES = ("quick", "test")
"""Profiles whose numbers mean nothing (their pages and REPORT.md say so)."""


def narrow(
  profile: Profile,
  seeds: Optional[int] = None,
  algos: Optional[Sequence[str]] = None,
  uni_seeds: Optional[int] = None,
) -> Profile:
  """The profile with other seeds per run (`seeds` for every run, `uni_seeds` for the uni-modal
  ones, applied after `seeds`) and / or only some algorithms' runs (for a first look at the full
  budgets in less time, or a pass that fits a slower machine; the experiments measure what the
  remaining runs allow).

  Raises:
    ValueError: seeds or uni_seeds < 1, or an algorithm the profile does not train.
  """
  changes, notes = {}, []
  if seeds is not None:
    changes.update(seeds=seeds, uni_seeds=None)
    notes.append(f"{seeds} seed(s)")
  if uni_seeds is not None:
    changes["uni_seeds"] = uni_seeds
    notes.append(f"{uni_seeds} seed(s) per uni-modal run")
  if algos is not None:
    known = set(profile.uni_algos) | {a for a, _ in profile.multi_variants}
    unknown = [a for a in algos if a not in known]
    if unknown or not algos:
      raise ValueError(f"algos must be a non-empty subset of {sorted(known)}, got {list(algos)}")
    changes["uni_algos"] = tuple(a for a in profile.uni_algos if a in algos)
    changes["multi_variants"] = tuple((a, v) for a, v in profile.multi_variants if a in algos)
    notes.append("only " + ", ".join(a for a in sorted(known) if a in algos))
  if not changes:
    return profile
  return dataclasses.replace(profile, narrowed="; ".join(filter(None, [profile.narrowed] + notes)), **changes)


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """One training run of the experiments."""

  name: str
  algo: str
  sensors: tuple
  variant: str  # 'uni' or a key of VARIANTS


def log(msg: str) -> None:
  """Progress line on stdout (host only)."""
  print(f"[experiments {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def results_dir(path: Optional[str] = None) -> str:
  """The results folder: `path`, else $MJX_RACER_RESULTS, else `results`; created."""
  path = path or os.environ.get(RESULTS_ENV) or "results"
  os.makedirs(path, exist_ok=True)
  return path


# --- runs ----------------------------------------------------------------------------
def run_specs(profile: Profile) -> Dict[str, RunSpec]:
  """Every run the profile trains, by name."""
  specs = {}
  for algo in profile.uni_algos:
    for sensor in SENSORS:
      specs[f"{algo}-{sensor}"] = RunSpec(f"{algo}-{sensor}", algo, (sensor,), "uni")
  for algo, variants in profile.multi_variants:
    for variant in variants:
      if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
      specs[f"{algo}-multi-{variant}"] = RunSpec(f"{algo}-multi-{variant}", algo, SENSORS, variant)
  return specs


def multi_name(algo: str, variant: str) -> str:
  return f"{algo}-multi-{variant}"


def has_run(profile: Profile, name: str) -> bool:
  return name in run_specs(profile)


def algos(profile: Profile) -> list:
  return [algo for algo, _ in profile.multi_variants]


def variant_runs(profile: Profile, algo: str, variants: Sequence[str]) -> list:
  """(variant, run name) of the profile's multimodal runs of `algo` among `variants` (in that order)."""
  return [(v, multi_name(algo, v)) for v in variants if has_run(profile, multi_name(algo, v))]


def group_runs(profile: Profile, algo: str, variants: Sequence[str] = ("none", "dropout", "sd", "sd-aux")) -> list:
  """Names of the runs of variant_runs: the multimodal group that experiments 2, 3 and 7 sweep together."""
  return [name for _, name in variant_runs(profile, algo, variants)]


def variant_of(name: str) -> str:
  """'sd-aux' of 'ddpg-multi-sd-aux'."""
  return name.rsplit("-multi-", 1)[1]


def train_config(profile: Profile, spec: RunSpec) -> config_lib.TrainConfig:
  """The validated TrainConfig of a run."""
  overrides = dict(
    profile.train, algo=spec.algo, sensors=",".join(spec.sensors), seeds=profile.seeds_of(spec), stop_when_lapped=False
  )  # the training curves cover the whole budget (presets.resolve turns the preset's patience off too)
  overrides.update(VARIANTS.get(spec.variant, dict(dropout="none")))
  if spec.variant == "sd-aux":
    overrides["aux_weight"] = profile.aux_weight
  return presets.resolve(preset_of(profile, spec), **overrides)


def run_dir(results: str, name: str) -> str:
  return os.path.join(results, "runs", name)


_ATTEMPTED: set = set()
"""(results folder, run name) of the runs this process has trained or tried to train."""


def _run_state(path: str, record: dict, config) -> str:
  """'done', 'partial' (same config, checkpoint before the end), 'stale' (other config) or 'missing'."""
  cfg_path, ckpt = os.path.join(path, run_folder.CONFIG_FILENAME), os.path.join(path, checkpoint.FILENAME)
  if not os.path.isfile(cfg_path):
    return "stale" if os.path.exists(path) else "missing"
  try:
    same = run_folder.read_record(path) == json.loads(json.dumps(record))
    done = checkpoint.read_manifest(ckpt)["meta"].get("chunks_done") if os.path.isfile(ckpt) else None
  except (OSError, ValueError):
    return "stale"
  if not same:
    return "stale"
  return "done" if done == config_lib.num_chunks(config) else "partial"


def _train_job(job: tuple) -> str:
  """Trains one run (in a worker process or inline); returns its name."""
  name, config, track_json, path, record, resume = job
  status = loop.run(config, track_json, path, resume=resume, record=record)
  if status != 0:
    raise RuntimeError(f"training {name} stopped with status {status}")
  return name


def ensure_runs(
  profile: Profile,
  results: str,
  names: Optional[Sequence[str]] = None,
  jobs: Optional[int] = None,
  retrain_stale: bool = False,
) -> Dict[str, str]:
  """Trains the runs that are missing (resumes partial ones); returns {name: run dir}.

  A run is tried once per process: when its training failed, later calls leave it missing
  (so the experiments that need it fail, and the others go on). A stale run (its config.json
  differs from what the profile asks for) is deleted and trained again only with
  `retrain_stale`: a pass that spans several sittings must not lose hours of runs to a changed
  preset without being told.

  Args:
    profile: the budget profile.
    results: the results folder (runs live in results/runs/<name>).
    names: which runs (default: all of the profile's).
    jobs: training processes side by side (default: profile.jobs).
    retrain_stale: delete and train again the runs whose configuration changed.
  Raises:
    ValueError naming the stale runs (before training any run) when not `retrain_stale`.
    RuntimeError naming the runs whose training failed (after training all the others).
  """
  specs = run_specs(profile)
  names = list(specs) if names is None else list(names)
  jobs_todo, stale = [], []
  for name in names:
    if (os.path.abspath(results), name) in _ATTEMPTED:
      continue
    config = train_config(profile, specs[name])
    track_json = load_track(config.track).to_json()
    record = config_lib.run_record(config, track_json, preset_of(profile, specs[name]))
    path = run_dir(results, name)
    state = _run_state(path, record, config)
    if state == "stale":
      stale.append(name)
    if state != "done":
      jobs_todo.append((name, config, track_json, path, record, state == "partial"))
  if stale and not retrain_stale:
    raise ValueError(
      f"{', '.join(stale)}: the cached run(s) in {os.path.join(results, 'runs')} have another configuration than "
      "the profile asks for (a preset or the profile changed). Pass --retrain-stale to delete and train them "
      "again, or move them away."
    )
  for name in stale:
    log(f"{name}: the cached run has another configuration; training it again")
    shutil.rmtree(run_dir(results, name))
    _forget_code(results, name)
  _ATTEMPTED.update((os.path.abspath(results), job[0]) for job in jobs_todo)
  if jobs_todo:
    _train_all(jobs_todo, jobs or profile.jobs, results)
  return {name: run_dir(results, name) for name in names}


def preset_of(profile: Profile, spec: RunSpec) -> str:
  """The name of the preset a run starts from (NAF runs: the profile's naf_preset, when it has one)."""
  return profile.naf_preset if spec.algo == "naf" and profile.naf_preset else profile.preset


def code_version() -> str:
  """`git describe --always --dirty` of the checkout the experiments run from ('unknown' outside git)."""
  try:
    out = subprocess.run(
      ["git", "describe", "--always", "--dirty", "--abbrev=7"],
      capture_output=True,
      text=True,
      timeout=10,
      cwd=os.path.dirname(os.path.abspath(__file__)),
    )
    return out.stdout.strip() or "unknown"
  except (OSError, subprocess.SubprocessError):
    return "unknown"


def _code_path(results: str, name: str) -> str:
  return os.path.join(results, "runs", CODE_DIR, f"{name}.json")


def record_code(results: str, name: str, resumed: bool) -> None:
  """Appends {'commit', 'started', 'resumed'} to the run's code record (before it trains)."""
  entries = run_code(results, name) + [
    {"commit": code_version(), "started": time.strftime("%Y-%m-%d %H:%M:%S"), "resumed": bool(resumed)}
  ]
  os.makedirs(os.path.dirname(_code_path(results, name)), exist_ok=True)
  with open(_code_path(results, name), "w") as f:
    json.dump(entries, f, indent=1)


def run_code(results: str, name: str) -> list:
  """The run's code record: one entry per start or resume ([] when none was recorded)."""
  try:
    with open(_code_path(results, name)) as f:
      return json.load(f)
  except (OSError, ValueError):
    return []


def _forget_code(results: str, name: str) -> None:
  if os.path.isfile(_code_path(results, name)):
    os.remove(_code_path(results, name))


def _train_all(todo: list, jobs: int, results: str) -> None:
  """Runs the training jobs, the camera ones first, `jobs` processes at a time, recording the
  code of each before it starts."""
  todo = sorted(todo, key=lambda j: -len(j[1].sensors) - 3 * ("camera" in j[1].sensors))
  t0 = time.time()
  log(f"training {len(todo)} run(s): {', '.join(j[0] for j in todo)} ({jobs} process(es), code {code_version()})")
  failed = []
  if jobs <= 1 or len(todo) == 1:
    for job in todo:
      record_code(results, job[0], resumed=job[5])
      failed += _try(lambda: _train_job(job), job[0])
  else:
    for job in todo:
      record_code(results, job[0], resumed=job[5])
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
      futures = {pool.submit(_train_job, job): job[0] for job in todo}
      for future in as_completed(futures):
        failed += _try(future.result, futures[future])
  log(f"training done in {time.time() - t0:.0f} s")
  if failed:
    raise RuntimeError(f"training failed for {', '.join(failed)}")


def _try(train_one: Callable, name: str) -> list:
  """[] when train_one() succeeds, else [name] (the error is logged)."""
  try:
    train_one()
  except Exception as e:  # noqa: BLE001 - one failed run must not stop the others
    log(f"training {name} FAILED: {type(e).__name__}: {e}")
    return [name]
  log(f"trained {name}")
  return []


def load_run(results: str, name: str) -> List[Policy]:
  """All seeds of a trained run, as Policies."""
  path = run_dir(results, name)
  first = load_policy(path, 0)
  return [first] + [load_policy(path, k) for k in range(1, first.config.seeds)]


def read_metrics(results: str, name: str) -> List[dict]:
  """Rows of the run's metrics.csv with numbers as floats (NaN where empty)."""
  with open(os.path.join(run_dir(results, name), "metrics.csv")) as f:
    return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _number(text: str) -> float:
  try:
    return float(text)
  except (TypeError, ValueError):
    return math.nan


# --- pooled evaluation sweeps ----------------------------------------------------------
def act_config(config: config_lib.TrainConfig) -> config_lib.TrainConfig:
  """The config with the training-only settings cleared: runs of the same algorithm, sensors and
  sizes then share one deterministic `act` (dropout, aux and the distillation at the end only
  change the parameters)."""
  agent = dataclasses.replace(config.agent, dropout="none", dropout_probs=None, aux_weight=0.0)
  distill = {f.name: f.default for f in dataclasses.fields(config) if f.name.startswith("distill_")}
  return dataclasses.replace(config, agent=agent, **distill)


def pool_policies(runs: Dict[str, List[Policy]]) -> tuple:
  """(policies, owners): all seeds of all runs as 'seeds' of one architecture, and the
  (run name, seed) of each. ValueError when the runs do not share an architecture."""
  base = act_config(next(iter(runs.values()))[0].config)
  pooled, owners = [], []
  for name, seeds in runs.items():
    for p in seeds:
      if act_config(p.config) != base:
        raise ValueError(
          f"run {name} has another architecture than {next(iter(runs))}; pool only "
          "runs with the same algorithm, sensors and sizes"
        )
      pooled.append(dataclasses.replace(p, config=base, seed=len(pooled)))
      owners.append((name, p.seed))
  return pooled, owners


def noise_levels(profile: Profile, sensors: Sequence[str] = SENSORS) -> dict:
  """{'clean': 0, 'noisy': {sensor: sigma}} as evaluate() takes them, for the sensors a policy
  observes (a uni-modal run's noisy level perturbs its one sensor)."""
  return {"clean": 0.0, "noisy": {s: sigma for s, sigma in profile.noise if s in sensors}}


def _sweep_key(profile: Profile, results: str, names: Sequence[str], role: str) -> str:
  hashes = []
  for name in names:
    config, track_json, _ = run_folder.read_run(run_dir(results, name))
    mtime = os.path.getmtime(os.path.join(run_dir(results, name), checkpoint.FILENAME))
    hashes.append([name, config_lib.config_hash(config, track_json), config.steps, mtime])
  settings = [
    SWEEP_FORMAT,
    profile.track(role),
    profile.eval_episodes,
    profile.eval_max_steps,
    list(profile.noise),
    profile.eval_seed,
    hashes,
  ]
  return hashlib.sha256(json.dumps(settings).encode()).hexdigest()[:16]


SWEEP_FORMAT = 3
"""Version of the cached sweeps' cells (2: with the per-episode score matrices; 3: the noisy
level only where experiment 2 reads it); part of the cache key, so that an older cache is
evaluated again rather than read."""

NOISY_VARIANT = "sd"
"""The multimodal variant whose noisy cells experiment 2 reads; sweep() evaluates the noisy
level for it alone, on the training circuit (every other cell it would make is unread)."""


def sweep(profile: Profile, results: str, names: Sequence[str], role: str) -> dict:
  """All sensor subsets of several runs of one architecture on a circuit, clean, and noisy for
  the NOISY_VARIANT run on the training circuit (experiment 2's).

  One evaluate() call (one compiled, vmapped sweep) pools the seeds of all runs for the clean
  level, a second one the noisy run's; the result is cached in results/runs/_sweeps/ and
  reused by experiments 2, 3 and 7. Episode e has the same start in both.

  Returns:
    {run name: {'clean' (, 'noisy'): {subset name: cell}}}; a cell holds score / laps /
    progress {'mean', 'std'} over seeds x episodes, 'off_track' (fraction), 'scores' (the
    (seeds, episodes) score matrix) and 'lapped' (per seed, the episodes that drove at least one
    lap).
  """
  names = list(names)
  key = _sweep_key(profile, results, names, role)
  path = os.path.join(results, "runs", "_sweeps", f"{names[0]}-{len(names)}-{profile.track(role)}-{key}.json")
  if os.path.isfile(path):
    with open(path) as f:
      return json.load(f)
  pooled, owners = pool_policies({name: load_run(results, name) for name in names})
  levels = noise_levels(profile, pooled[0].sensors)
  log(f"sweep {', '.join(names)} on {profile.track(role)} ({role})")
  out = split_pooled(_evaluate(profile, role, pooled, levels["clean"]), owners, "clean")
  noisy = [i for i, (name, _) in enumerate(owners) if role == ROLES[0] and variant_of_run(name) == NOISY_VARIANT]
  if noisy:
    log(f"sweep {owners[noisy[0]][0]} noisy on {profile.track(role)}")
    table = _evaluate(profile, role, [pooled[i] for i in noisy], levels["noisy"])
    for name, cells in split_pooled(table, [owners[i] for i in noisy], "noisy").items():
      out[name].update(cells)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(out, f)
  return out


def _evaluate(profile: Profile, role: str, policies: list, level) -> dict:
  """{subset: cell}: an all-subsets sweep of `policies` at one noise level."""
  result = ev.evaluate(
    policies,
    tracks=[profile.track(role)],
    episodes=profile.eval_episodes,
    noise=[level],
    failures="all-subsets",
    key=profile.eval_seed,
    max_steps=profile.eval_max_steps,
    log=log,
  )
  return next(iter(next(iter(result["tracks"].values())).values()))


def variant_of_run(name: str) -> str:
  """The variant of a multimodal run's name, '' for any other run."""
  return variant_of(name) if "-multi-" in name else ""


def split_pooled(cells: dict, owners: list, level: str) -> dict:
  """{run: {level: {subset: cell}}}: per-run cells from a pooled evaluate() table of one noise
  level ({subset: cell}) whose seeds `owners` (run name, seed) are."""
  out = {}
  for subset, cell in cells.items():
    raw = {k: np.asarray(cell["raw"][k], np.float64) for k in ("score", "laps", "progress", "off_track")}
    for name in dict.fromkeys(n for n, _ in owners):
      rows = [i for i, (n, _) in enumerate(owners) if n == name]
      out.setdefault(name, {}).setdefault(level, {})[subset] = summarize({k: v[rows] for k, v in raw.items()})
  return out


def summarize(part: Dict[str, np.ndarray]) -> dict:
  """Cell statistics from per-seed x per-episode outcome arrays (K, E)."""
  cell = {k: {"mean": float(np.mean(part[k])), "std": float(np.std(part[k]))} for k in ("score", "laps", "progress")}
  cell["off_track"] = float(np.mean(part["off_track"]))
  cell["scores"] = np.asarray(part["score"], np.float64).tolist()
  cell["lapped"] = [int(x) for x in np.sum(np.asarray(part["laps"]) >= 1, axis=1)]
  return cell


# --- writing results -------------------------------------------------------------------
def fmt(mean: float, std: Optional[float] = None, digits: int = 2, unit: str = "") -> str:
  """'1.23 ± 0.45' (or '1.23', with `unit` after the mean); 'n/a' for None or NaN."""
  if mean is None or not np.isfinite(mean):
    return "n/a"
  text = f"{mean:.{digits}f}{unit}"
  return text if std is None or not np.isfinite(std) else f"{text} ± {std:.{digits}f}"


def md_table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
  """A Markdown table."""
  lines = ["| " + " | ".join(str(h) for h in headers) + " |", "|" + "---|" * len(headers)]
  lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
  return "\n".join(lines)


def claim(text: str, paper: str, ours: str, verdict: Optional[str], runs: Sequence[str] = ()) -> dict:
  """One claim of the paper next to our measurement (with its intervals); verdict one of
  experiments.stats.VERDICTS, or None when it could not be measured; runs: the runs it compares (the report
  does not count a claim whose runs do not drive)."""
  if verdict is not None and verdict not in intervals.VERDICTS:
    raise ValueError(f"verdict: one of {intervals.VERDICTS} or None, got {verdict!r}")
  return dict(claim=text, paper=paper, ours=ours, verdict=verdict, runs=list(runs))


def verdict_text(verdict: Optional[str]) -> str:
  return "not measured" if verdict is None else verdict


def judge(profile: Profile, func: Callable, *matrices, direction: int = 1, no_effect: float = 0.0) -> tuple:
  """(experiments.stats.Estimate of func(*matrices), its verdict for a claimed `direction` from `no_effect`),
  with the profile's bootstrap replications and evaluation seed."""
  est = intervals.effect(func, *matrices, reps=profile.bootstrap_reps, seed=profile.eval_seed)
  return est, intervals.verdict(est, direction=direction, no_effect=no_effect)


def difference(profile: Profile, x, y, direction: int = 1) -> tuple:
  """(experiments.stats.compare of IQM(x) - IQM(y), its verdict): direction +1 claims x above y."""
  est = intervals.compare(x, y, reps=profile.bootstrap_reps, seed=profile.eval_seed)
  return est, intervals.verdict(est, direction=direction)


def iqm_text(profile: Profile, scores, digits: int = 1) -> str:
  """'IQM [low, high]' of a score matrix."""
  return intervals.iqm_interval(scores, reps=profile.bootstrap_reps, seed=profile.eval_seed).text(digits)


def finite_per_seed(values: Sequence) -> Optional[np.ndarray]:
  """The finite ones of per-seed values (None and NaN left out) as a (seeds, 1) matrix, or None
  when there is none."""
  v = [x for x in values if x is not None and np.isfinite(x)]
  return intervals.per_seed(v) if v else None


def per_seed_claim(
  profile: Profile,
  text: str,
  paper: str,
  before: list,
  after: list,
  runs: Sequence[str],
  direction: int = -1,
  digits: int = 2,
  unit: str = "",
) -> dict:
  """A claim that a per-seed metric moves from `before` (the baseline policy's seeds) to `after`
  in `direction` (-1: lower), judged by the interval of IQM(after) - IQM(before); not measured
  without finite values on both sides."""
  ma, mb = finite_per_seed(after), finite_per_seed(before)
  if ma is None or mb is None:
    return claim(text, paper, "no finite value", None, runs)
  est, word = difference(profile, ma, mb, direction=direction)
  ours = (
    f"IQM over seeds {iqm_text(profile, mb, digits)} -> {iqm_text(profile, ma, digits)}{unit}; "
    f"difference {est.text(digits)}"
  )
  return claim(text, paper, ours, word, runs)


def bars(profile: Profile, matrices: Sequence) -> dict:
  """A bar series' values and 95% intervals: the IQM of each score matrix (NaN for None)."""
  ests = [
    intervals.Estimate(math.nan, math.nan, math.nan)
    if m is None
    else intervals.iqm_interval(m, reps=profile.bootstrap_reps, seed=profile.eval_seed)
    for m in matrices
  ]
  return {"values": [e.point for e in ests], "low": [e.low for e in ests], "high": [e.high for e in ests]}


def cell_scores(cells: Sequence[dict]) -> np.ndarray:
  """The (seeds, episodes) matrix of the mean score over several sweep cells (sensor subsets on
  the same seeded episodes), for instance the expected score under a random working subset."""
  return np.mean([np.asarray(c["scores"], np.float64) for c in cells], axis=0)


def stats(values: Sequence[float]) -> dict:
  """{'mean', 'std', 'values'} of finite values (NaN mean when none)."""
  v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
  mean = float(v.mean()) if v.size else math.nan
  std = float(v.std()) if v.size else math.nan
  return {"mean": mean, "std": std, "values": [float(x) for x in v]}


def write_outputs(results: str, stem: str, data: dict, markdown: str) -> list:
  """Writes results/<stem>.json and results/<stem>.md; returns the paths."""
  data = dict(data, generated=time.strftime("%Y-%m-%d %H:%M:%S"))
  paths = [os.path.join(results, f"{stem}.json"), os.path.join(results, f"{stem}.md")]
  with open(paths[0], "w") as f:
    json.dump(_plain(data), f, indent=1)
  with open(paths[1], "w") as f:
    f.write(markdown.rstrip() + "\n")
  log(f"wrote {paths[0]}, {paths[1]}")
  return paths


def _plain(x):
  """JSON-safe copy: NumPy to Python, NaN / inf to None."""
  if isinstance(x, dict):
    return {str(k): _plain(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_plain(v) for v in x]
  if isinstance(x, np.ndarray):
    return _plain(x.tolist())
  if isinstance(x, (np.floating, float)):
    return float(x) if np.isfinite(x) else None
  if isinstance(x, np.integer):
    return int(x)
  return x


def finish(
  folder: str,
  stem: str,
  number: int,
  title: str,
  profile: Profile,
  body: str,
  claims: list,
  figures: Sequence[str],
  **data,
) -> dict:
  """Writes an experiment's JSON (data + claims + figures) and its Markdown page into the results
  folder; returns the data."""
  figures = [os.path.basename(f) for f in figures]
  body = body.rstrip() + "\n\n" + "\n\n".join(f"![{os.path.splitext(f)[0]}]({f})" for f in figures)
  data = dict(experiment=number, title=title, profile=profile.name, commit=code_version(), **data)
  data.update(claims=claims, figures=figures)
  write_outputs(folder, stem, data, experiment_markdown(title, profile, body, claims))
  return data


def experiment_markdown(title: str, profile: Profile, body: str, claims: Sequence[dict]) -> str:
  """The Markdown page of one experiment: title, profile note, tables, claims."""
  lines = [f"# {title}", "", profile_note(profile), "", body.rstrip(), "", "## Claims", ""]
  lines.append(
    md_table(
      ["claim", "paper", "ours", "verdict"],
      [[c["claim"], c["paper"], c["ours"], verdict_text(c["verdict"])] for c in claims],
    )
  )
  return "\n".join(lines)


def profile_label(profile: Profile) -> str:
  """The profile's name in backticks, with what `narrow` changed."""
  return f"`{profile.name}`" + (f" (narrowed: {profile.narrowed})" if profile.narrowed else "")


def profile_note(profile: Profile, warn: bool = True) -> str:
  """One line on the profile's budgets (with the quick profile's warning when `warn`)."""
  steps = dict(profile.train).get("steps", presets.PRESETS[profile.preset].steps)
  tracks = ", ".join(f"{role} circuit `{track}`" for role, track in profile.tracks)
  seeds = f"{profile.seeds} seed(s) per run"
  if profile.uni_seeds is not None and profile.uni_seeds != profile.seeds:
    seeds = f"{profile.seeds} seed(s) per multimodal run and {profile.uni_seeds} per uni-modal one"
  text = f"Profile {profile_label(profile)}: {seeds}, {steps} env steps per seed, {tracks}."
  if warn and profile.name in TINY_PROFILES:
    text += " **Tiny budgets: these numbers only show that the pipeline runs; they mean nothing.**"
  return text


def cli(main: Callable, argv: Optional[Sequence[str]] = None) -> int:
  """Command line of one experiment script: --profile quick|full, --results DIR."""
  parser = argparse.ArgumentParser(description=(main.__doc__ or "").strip().splitlines()[0])
  parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
  parser.add_argument("--results", help=f"results folder (default ${RESULTS_ENV} or results)")
  args = parser.parse_args(argv)
  main(PROFILES[args.profile], results_dir(args.results))
  return 0
