"""Issue 5, reliability: bad input through `mjx-racer train` and the Python API, and faults
during a run (non-finite physics, divergence, SIGKILL mid-checkpoint, a full disk).

Every run here uses the smoke preset's device-side settings on the tiny track with a short
run (SHORT, as in test_train.py), so the whole file shares one compiled training chunk.
Bad input must give one stderr line naming what is wrong and what is allowed, exit status 2,
the same message as the API's ValueError, and leave an existing run directory untouched
(names, sizes, mtimes and contents compared before and after).
"""

import ast
import csv
import dataclasses
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_racer.training import checkpoint, config as config_lib, loop, presets, run_folder
from mjx_racer.training import trainer as trainer_lib
from mjx_racer.training.carry import seed_keys
from mjx_racer import cli
from mjx_racer.learn import replay
from mjx_racer.training.logger import Logger
from mjx_racer.sim.track import load_track

REPO = Path(__file__).resolve().parent.parent
TRACK = load_track("tiny").to_json()
SHORT = dataclasses.replace(presets.SMOKE, steps=3_200, log_every=800, eval_every=1_600, checkpoint_every=1_600)
EVERY_CHUNK = dataclasses.replace(SHORT, checkpoint_every=800)
"""SHORT with a checkpoint after each of its 4 chunks (host-only change: same compiled chunk)."""
TIMING = ("wall_time_s", "steps_per_s")


def _rows(run_dir):
  with open(os.path.join(run_dir, "metrics.csv")) as f:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _snapshot(folder):
  """{name: (size, mtime_ns, sha256)} of everything in a folder (recursively)."""
  out = {}
  for root, dirs, files in os.walk(folder):
    for name in dirs + files:
      path = os.path.join(root, name)
      st = os.stat(path)
      digest = hashlib.sha256(open(path, "rb").read()).hexdigest() if os.path.isfile(path) else None
      out[os.path.relpath(path, folder)] = (st.st_size, st.st_mtime_ns, digest)
  return out


def _chunks_done(run_dir):
  return checkpoint.read_manifest(os.path.join(run_dir, checkpoint.FILENAME))["meta"]["chunks_done"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  """An uninterrupted EVERY_CHUNK run written as the CLI writes it (config.json included)."""
  run_dir = str(tmp_path_factory.mktemp("reference") / "run")
  record = config_lib.run_record(EVERY_CHUNK, TRACK, "smoke")
  assert loop.run(EVERY_CHUNK, TRACK, run_dir, record=record) == 0
  return run_dir


@pytest.fixture
def smoke_is_short(monkeypatch):
  """`--config smoke --steps 3200` resolves to EVERY_CHUNK in this process."""
  monkeypatch.setitem(presets.PRESETS, "smoke", dataclasses.replace(EVERY_CHUNK, steps=presets.SMOKE.steps))


def _cli(capsys, *argv):
  """(exit status, non-empty stderr lines) of `mjx-racer train ARGV` run in this process."""
  try:
    code = cli.main(["train", *map(str, argv)])
  except SystemExit as e:  # argparse errors
    code = e.code
  err = capsys.readouterr().err.replace("\r", "\n")
  return code, [l for l in err.splitlines() if l.strip() and not l.startswith("\033[K[")]


def _one_line_error(code, lines, *words):
  assert code == 2, (code, lines)
  assert len(lines) == 1, lines
  for w in words:
    assert w in lines[0], (w, lines[0])
  return lines[0].removeprefix("mjx-racer: error: ")


# --- bad options: one line, status 2, same message as the API, nothing written --------------

BAD_OPTIONS = {
  # id: (CLI args, resolve() overrides for the API or None, words: what is wrong, what is allowed)
  "unknown_sensor": (
    ["--sensors", "physical,sonar"],
    dict(sensors="physical,sonar"),
    ("'sonar'", "physical, laser, camera"),
  ),
  "empty_sensor_set": (["--sensors", ","], dict(sensors=","), ("empty", "non-empty subset")),
  "negative_dropout_prob": (
    ["--dropout-probs=-0.2,0.6,0.6"],
    dict(dropout_probs=(-0.2, 0.6, 0.6)),
    ("dropout_probs", "non-negative"),
  ),
  "dropout_probs_not_summing_to_1": (
    ["--dropout-probs", "0.5,0.5,0.5"],
    dict(dropout_probs=(0.5, 0.5, 0.5)),
    ("dropout_probs", "sum to 1"),
  ),
  "dropout_probs_weighing_the_empty_set": (
    ["--dropout-probs", "0.1,0.3,0.3,0.3"],
    dict(dropout_probs=(0.1, 0.3, 0.3, 0.3)),
    ("empty configuration", "probability 0"),
  ),
  "dropout_probs_not_numbers": (["--dropout-probs", "half,half"], None, ("--dropout-probs", "numbers")),
  "zero_steps": (["--steps", "0"], dict(steps=0), ("steps", ">= 1", "0")),
  "negative_steps": (["--steps", "-5"], dict(steps=-5), ("steps", ">= 1", "-5")),
  "zero_envs": (["--num-envs", "0"], dict(num_envs=0), ("num_envs", ">= 1")),
  "negative_envs": (["--num-envs", "-2"], dict(num_envs=-2), ("num_envs", ">= 1")),
  "minibatch_larger_than_replay": (
    ["--batch-size", "100000"],
    dict(batch_size=100_000),
    ("batch_size", "usable replay size"),
  ),
  "unknown_algorithm": (["--algo", "ppo"], dict(algo="ppo"), ("'ppo'", "'ddpg' or 'naf'")),
  "unknown_dropout": (["--dropout", "block"], dict(dropout="block"), ("'block'", "'sensor'")),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_option_one_line_exit_2_and_nothing_written(case, reference, tmp_path, capsys):
  argv, overrides, words = BAD_OPTIONS[case]
  run_dir = shutil.copytree(reference, tmp_path / "run")  # an existing run: --out must not touch it
  before = _snapshot(run_dir)
  message = _one_line_error(*_cli(capsys, "--config", "smoke", "--out", run_dir, *argv), *words)
  assert _snapshot(run_dir) == before
  if overrides is not None:
    with pytest.raises(ValueError) as api:
      presets.resolve("smoke", **overrides)
    assert str(api.value) == message


def test_unknown_preset(tmp_path, capsys):
  message = _one_line_error(
    *_cli(capsys, "--config", "huge", "--out", tmp_path / "r"), "'huge'", ", ".join(presets.PRESETS)
  )
  with pytest.raises(ValueError) as api:
    presets.resolve("huge")
  assert str(api.value) == message
  assert not (tmp_path / "r").exists()


def test_new_run_refuses_an_existing_run(reference, tmp_path, capsys):
  run_dir = shutil.copytree(reference, tmp_path / "run")
  before = _snapshot(run_dir)
  _one_line_error(*_cli(capsys, "--config", "smoke", "--out", run_dir), "already holds a run", "--resume")
  assert _snapshot(run_dir) == before


# --- bad resume: not a run, edited config, foreign or damaged checkpoint -------------------------


def _not_a_run(run_dir):
  shutil.rmtree(run_dir)
  os.makedirs(run_dir)
  Path(run_dir, "notes.txt").write_text("not a run")


def _garbage_config(run_dir):
  Path(run_dir, "config.json").write_text('{"agent": ')


def _record_with(run_dir, **changes):
  """Rewrites config.json as if the run had other settings (TrainConfig or AgentConfig fields)."""
  config, track_json, _ = run_folder.read_run(run_dir)
  agent = {k: v for k, v in changes.items() if k in config_lib.AGENT_FIELDS}
  config = dataclasses.replace(
    config, agent=dataclasses.replace(config.agent, **agent), **{k: v for k, v in changes.items() if k not in agent}
  ).validate()
  Path(run_dir, "config.json").write_text(json.dumps(config_lib.run_record(config, track_json, "smoke")))


def _truncate_checkpoint(run_dir):
  path = Path(run_dir, checkpoint.FILENAME)
  path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_checkpoint_byte(run_dir):
  path = Path(run_dir, checkpoint.FILENAME)
  data = bytearray(path.read_bytes())
  data[len(data) // 3] ^= 0xFF  # inside the replay buffer's stored bytes
  path.write_bytes(bytes(data))


BAD_RESUMES = {
  # id: (how the run folder is damaged, extra CLI args, words: what is wrong, what is allowed)
  "not_a_run": (_not_a_run, [], ("not a training run", "config.json", "--out")),
  "garbage_config_json": (_garbage_config, [], ("config.json", "not a valid run configuration")),
  "zero_steps": (None, ["--steps", "0"], ("steps must be an int >= 1",)),
  "fewer_steps_than_done": (None, ["--steps", "2400"], ("steps must be >= the 3200 env steps", "2400")),
  "other_options": (None, ["--num-envs", "4"], ("only --steps may change", "--num-envs")),
  "other_sensor_set": (
    lambda d: _record_with(d, sensors=("physical",)),
    [],
    ("sensors=['physical', 'laser']", "sensors=['physical']", "only continues the run"),
  ),
  "other_architecture": (
    lambda d: _record_with(d, hidden=32),
    [],
    ("agent.hidden=64", "agent.hidden=32", "only continues the run"),
  ),
  "other_algorithm": (lambda d: _record_with(d, algo="naf"), [], ("algo='ddpg'", "algo='naf'")),
  "truncated_checkpoint": (_truncate_checkpoint, [], ("corrupted or truncated checkpoint", "restore")),
  "corrupted_checkpoint": (_flip_checkpoint_byte, [], ("corrupt", "checkpoint.npz", "restore")),
}


@pytest.mark.parametrize("case", sorted(BAD_RESUMES))
def test_bad_resume_one_line_exit_2_and_nothing_written(case, reference, tmp_path, capsys):
  damage, argv, words = BAD_RESUMES[case]
  run_dir = str(shutil.copytree(reference, tmp_path / "run"))
  if damage is not None:
    damage(run_dir)
  before = _snapshot(run_dir)
  message = _one_line_error(*_cli(capsys, "--resume", run_dir, *argv), *words)
  assert _snapshot(run_dir) == before
  if not argv:  # the Python API says the same
    with pytest.raises(ValueError) as api:
      config, track_json, _ = run_folder.read_run(run_dir)
      loop.run(config, track_json, run_dir, resume=True)
    assert str(api.value) == message
    assert _snapshot(run_dir) == before


def test_bad_input_in_a_fresh_interpreter_has_no_traceback(reference, tmp_path):
  """What a user sees: the real command, one stderr line, status 2 (a damaged checkpoint)."""
  run_dir = str(shutil.copytree(reference, tmp_path / "run"))
  _truncate_checkpoint(run_dir)
  proc = subprocess.run(
    [sys.executable, "-m", "mjx_racer.cli", "train", "--resume", run_dir],
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=300,
  )
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
  assert len(lines) == 1 and "corrupted or truncated checkpoint" in lines[0], proc.stderr


def test_validation_never_uses_assert():
  """`python -O` strips asserts, so no library code may validate with them."""
  for path in sorted((REPO / "mjx_racer").rglob("*.py")):
    tree = ast.parse(path.read_text(), str(path))
    lines = [node.lineno for node in ast.walk(tree) if isinstance(node, ast.Assert)]
    assert not lines, f"{path.relative_to(REPO)}: assert at lines {lines}"


# --- faults during a run ---------------------------------------------------------------------


def _poison(tree, where: str, row=None):
  """A copy of a host pytree with NaN in every float leaf whose path contains `where`
  (only index `row` of the leaf's second axis, the env axis, when given)."""

  def leaf(path, x):
    if where not in jax.tree_util.keystr(path) or not np.issubdtype(x.dtype, np.floating):
      return x
    x = np.array(x)
    if row is None:
      x[...] = np.nan
    else:
      x[:, row] = np.nan
    return x

  return jax.tree_util.tree_map_with_path(leaf, tree)


def _on_device(trainer, host_carry):
  """A host carry back on the device with the loop's shardings (as run_folder.restore puts it), so
  the chunk compiled for the loop's carry is the one called: another input sharding compiles it again."""
  return jax.device_put(host_carry, trainer.layout.shardings())


def test_nonfinite_physics_resets_only_that_env_and_is_never_learned_from(tmp_path):
  trainer = trainer_lib.make_trainer(SHORT, json.dumps(TRACK, sort_keys=True))
  carry, _ = trainer.chunk(trainer.init(seed_keys(SHORT)), np.int32(0))
  host = jax.device_get(carry)
  # chunk 1 (steps 100..199) is still warm-up: actions do not depend on what env 0 does
  clean, clean_summary = jax.device_get(trainer.chunk(_on_device(trainer, host), np.int32(1)))
  poisoned = _poison(host, ".env_state.pipeline_state.data.qvel", row=0)  # env 0 of seed 0 explodes
  bad, summary = jax.device_get(trainer.chunk(_on_device(trainer, poisoned), np.int32(1)))
  assert float(summary["nonfinite_steps"][0]) == 1.0 and float(clean_summary["nonfinite_steps"][0]) == 0.0
  buf, ref = bad.buffer, clean.buffer
  slot = 100  # the step that went non-finite (per-env capacity 2000: no wrap yet)
  assert buf.truncation[0, slot, 0] and not buf.done[0, slot, 0] and buf.reward[0, slot, 0] == 0.0
  assert buf.is_first[0, slot + 1, 0]  # env 0 was reset right after
  sample = jax.jit(replay.sample, static_argnums=2)  # the discarded transition is drawn, but never weighed
  batch = jax.device_get(sample(jax.tree_util.tree_map(lambda x: x[0], buf), jax.random.PRNGKey(0), 32_768))
  drawn = np.all(batch.obs["physical"] == buf.frames["physical"][0, slot, 0], axis=1)
  assert drawn.any() and np.all(batch.weight[drawn] == 0.0) and batch.weight.mean() > 0.9
  for name, a, b in (
    ("reward", buf.reward, ref.reward),
    ("is_first", buf.is_first, ref.is_first),
    ("physical", buf.frames["physical"], ref.frames["physical"]),
    ("laser", buf.frames["laser"], ref.frames["laser"]),
  ):
    np.testing.assert_array_equal(a[0, slot:200, 1:], b[0, slot:200, 1:], err_msg=f"{name}: other envs changed")
    assert not np.array_equal(a[0, slot + 1 : 200, 0], b[0, slot + 1 : 200, 0]), f"{name}: env 0 was not reset"
  for x in jax.tree_util.tree_leaves((bad.buffer, bad.env_state.obs, bad.train_state)):
    assert not np.issubdtype(x.dtype, np.floating) or np.all(np.isfinite(x))
  logger = Logger(str(tmp_path), 1, 1)  # the count reaches metrics.csv
  logger.add_chunk(summary)
  logger.write_rows(1600)
  logger.close()
  assert [r["nonfinite_steps"] for r in _rows(tmp_path)] == ["1.0"]


def test_nonfinite_parameters_stop_training_and_keep_the_last_checkpoint(tmp_path, capsys, monkeypatch):
  real_make_trainer, kept = trainer_lib.make_trainer, {}
  ckpt = tmp_path / "run" / checkpoint.FILENAME

  def make_diverging_trainer(config, track_json):
    trainer = real_make_trainer(config, track_json)

    def chunk(carry, c):
      if int(c) == 2:  # after the checkpoint at 1600 steps, the parameters blow up inside chunk 3
        kept.update(bytes=ckpt.read_bytes(), mtime=ckpt.stat().st_mtime_ns)
        carry = _on_device(trainer, _poison(jax.device_get(carry), ".train_state.params"))
      return trainer.chunk(carry, c)

    return dataclasses.replace(trainer, chunk=chunk)

  def save_and_wait(writer, carry, meta):  # the checkpoint at 1600 steps is on disk when chunk 3 reads it
    real_save(writer, carry, meta)
    writer.wait()

  real_save = run_folder.CheckpointWriter.save
  monkeypatch.setattr(run_folder.CheckpointWriter, "save", save_and_wait)
  monkeypatch.setattr(trainer_lib, "make_trainer", make_diverging_trainer)
  monkeypatch.setitem(presets.PRESETS, "smoke", dataclasses.replace(SHORT, steps=presets.SMOKE.steps))
  code, lines = _cli(capsys, "--config", "smoke", "--steps", 3200, "--out", tmp_path / "run")
  assert code == loop.DIVERGED, lines
  assert "training diverged: non-finite parameters" in lines[-1] and "1600-2400" in lines[-1], lines
  assert "last good checkpoint" in lines[-1] and "1600 env steps) is kept" in lines[-1], lines
  assert ckpt.read_bytes() == kept["bytes"] and ckpt.stat().st_mtime_ns == kept["mtime"]
  assert _chunks_done(tmp_path / "run") == 2 and len(_rows(tmp_path / "run")) == 2


KILLABLE = r"""
import dataclasses, io, os, sys, time
import numpy as np
from mjx_racer import cli
from mjx_racer.training import presets
marker = sys.argv[1]
presets.PRESETS["smoke"] = dataclasses.replace(presets.SMOKE, log_every=800, eval_every=1600,
                                                  checkpoint_every=800)
real_savez, calls = np.savez, []
def savez(f, **arrays):
  calls.append(1)
  if len(calls) == 2:  # the second checkpoint: write half of it, say so, and hang until killed
    buf = io.BytesIO()
    real_savez(buf, **arrays)
    f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
    f.flush()
    os.fsync(f.fileno())
    open(marker, "w").close()
    time.sleep(600)
  real_savez(f, **arrays)
np.savez = savez
sys.exit(cli.main(sys.argv[2:]))
"""
"""`mjx-racer train ARGS` with the smoke preset checkpointing every chunk, frozen half-way
through writing its second checkpoint (the test SIGKILLs it there)."""


@pytest.mark.slow
def test_sigkill_mid_checkpoint_loses_only_the_chunk_and_resume_is_exact(reference, tmp_path, capsys):
  run_dir, marker = tmp_path / "run", tmp_path / "writing"
  with open(tmp_path / "stderr.txt", "w") as err:
    proc = subprocess.Popen(
      [
        sys.executable,
        "-c",
        KILLABLE,
        str(marker),
        "train",
        "--config",
        "smoke",
        "--steps",
        "3200",
        "--out",
        str(run_dir),
      ],
      cwd=REPO,
      stdout=subprocess.DEVNULL,
      stderr=err,
    )
    deadline = time.time() + 400
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
      time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
  assert marker.exists(), (tmp_path / "stderr.txt").read_text()
  assert proc.returncode == -signal.SIGKILL
  leftovers = [n for n in os.listdir(run_dir) if n.endswith(".tmp")]
  assert len(leftovers) == 1  # the half-written checkpoint
  assert _chunks_done(run_dir) == 1  # the last complete checkpoint: 1 of 4 chunks
  code, lines = _cli(capsys, "--resume", run_dir)
  assert code == 0, lines
  assert _chunks_done(run_dir) == 4
  assert not [n for n in os.listdir(run_dir) if n.endswith(".tmp")]  # the next good save removed it
  assert _rows(run_dir) == _rows(reference)  # identical to the run left alone


def test_resume_before_the_first_checkpoint_starts_over(reference, tmp_path, capsys):
  run_dir = tmp_path / "run"
  os.makedirs(run_dir)
  shutil.copy(Path(reference, "config.json"), run_dir)  # killed during compilation: no checkpoint yet
  Path(run_dir, "metrics.csv").write_text("seed,env_steps\n0,8")
  code, lines = _cli(capsys, "--resume", run_dir)
  assert code == 0 and any("starting the run from the beginning" in l for l in lines), lines
  assert _rows(run_dir) == _rows(reference)


def _failing_savez(real_savez, which: str, nth: int):
  """np.savez that writes a few bytes and raises ENOSPC at the nth save of `which` ('checkpoint' or 'best')."""
  calls = []

  def savez(f, **arrays):
    main = b"chunks_done" in bytes(arrays[checkpoint.MANIFEST])  # only checkpoint.npz records it
    calls.append(main == (which == "checkpoint"))
    if sum(calls) == nth and calls[-1]:
      f.write(b"PK\x03\x04 the first bytes")
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    real_savez(f, **arrays)

  return savez


def test_disk_full_while_saving_the_best_checkpoint_says_so(tmp_path, capsys, monkeypatch, smoke_is_short):
  monkeypatch.setattr(checkpoint.np, "savez", _failing_savez(np.savez, "best", 1))
  run_dir = tmp_path / "run"
  code, lines = _cli(capsys, "--config", "smoke", "--steps", 3200, "--out", run_dir)
  assert code == 2, lines
  assert "No space left on device" in lines[-1] and "best checkpoint was not written" in lines[-1], lines
  assert str(run_dir / checkpoint.BEST_FILENAME) in lines[-1]
  assert not [n for n in os.listdir(run_dir) if n.endswith(".tmp")]


def test_disk_full_keeps_the_previous_checkpoint(reference, tmp_path, capsys, monkeypatch, smoke_is_short):
  real_savez = np.savez
  monkeypatch.setattr(checkpoint.np, "savez", _failing_savez(real_savez, "checkpoint", 2))
  run_dir = tmp_path / "run"
  code, lines = _cli(capsys, "--config", "smoke", "--steps", 3200, "--out", run_dir)
  assert code == 2, lines
  assert "No space left on device" in lines[-1] and "previous one is kept" in lines[-1], lines
  assert str(run_dir / checkpoint.FILENAME) in lines[-1]
  assert _chunks_done(run_dir) == 1 and not [n for n in os.listdir(run_dir) if n.endswith(".tmp")]
  monkeypatch.setattr(checkpoint.np, "savez", real_savez)  # space freed: the run continues from it
  code, lines = _cli(capsys, "--resume", run_dir)
  assert code == 0, lines
  assert _rows(run_dir) == _rows(reference)


def test_unwritable_run_dir_one_line_exit_2(tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("a file where the run folder should go")
  _one_line_error(*_cli(capsys, "--config", "smoke", "--steps", 3200, "--out", blocker / "run"), str(blocker))
  assert blocker.read_text() == "a file where the run folder should go"
