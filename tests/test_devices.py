"""Tests of training on several devices and processes (sharding.make_mesh, `--devices`, jax.distributed).

XLA_FLAGS must be set before JAX starts, so every run here is a subprocess: the CPU
is split into 2 host devices (--xla_force_host_platform_device_count=2), or two
processes of one device each meet through jax.distributed on localhost. The
training runs start together when the first test needs them and run in parallel.
Each is the smoke preset on the tiny track with the physical sensor alone (the
cheapest program to compile) and a metrics row per chunk of 800 env steps: chunks
1-2 are warm-up (random actions, no update), chunk 3 makes 100 gradient updates
(U = 2 from env step 2000).

What "the same run" means here:
- warm-up rows agree to float32 rounding on any device count: env i gets the same
  random numbers whatever the split, so its episode is the same bit for bit; only
  the rows' means over envs (reward_mean) are sums over devices, whose order XLA
  picks per CPU (on some CPUs they differ in the last bit). A 2-device checkpoint
  taken there and resumed on 1 device then gives exactly the 1-device run's rows
  with updates;
- rows with updates agree to rtol 1e-4. A 2-device update sums the minibatch's
  gradients, batch-norm statistics and losses as two partial sums plus an
  all-reduce, so it differs by float32 rounding (3e-7 to 5e-6 measured here
  after 100 updates); another draw of the same minibatch size shifts the losses
  by 2e-2 to 2e-1 and the rewards by 0.1 to 0.5. The comparison stops there:
  RL training is chaotic, and a few hundred updates later rounding differences
  have grown into different episodes (e.g. one more crash), as between any two
  float reduction orders.
"""

import csv
import json
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest

TWO_DEVICES = "--xla_force_host_platform_device_count=2"
CHUNK = 800  # env steps per chunk of the smoke preset (100 steps x 8 envs); warm-up ends at 2000
TIMING = ("wall_time_s", "steps_per_s")
RTOL = 1e-4

TRAIN = r"""
import dataclasses, os, signal, sys
from mjx_racer import cli
from mjx_racer.training import loop, presets
# the smoke preset with a metrics row after every chunk and no evaluation episode (its compile is slow)
presets.PRESETS["smoke"] = dataclasses.replace(presets.SMOKE, log_every=800, eval_every=0)
stop = int(os.environ.get("CTRL_C_AFTER_CHUNK", 0))  # as if Ctrl-C came then: checkpoint and exit 130
if stop:
  run = loop.run
  loop.run = lambda *a, **kw: run(*a, on_chunk=lambda c: c == stop and signal.raise_signal(signal.SIGINT), **kw)
sys.exit(cli.main(["train"] + sys.argv[1:]))
"""
SMOKE = ["--config", "smoke", "--track", "tiny", "--sensors", "physical"]

LAYOUT = r"""
import dataclasses, json, re
import jax
import numpy as np
from mjx_racer.sim.track import load_track
from mjx_racer.training import presets, trainer as trainer_lib
from mjx_racer.training.carry import seed_keys
config = dataclasses.replace(presets.SMOKE, log_every=800, eval_every=0, start_speed_max=10.0, start_history=True)
trainer = trainer_lib.make_trainer(config, json.dumps(load_track("tiny").to_json(), sort_keys=True), 2)
carry = trainer.init(np.asarray(seed_keys(config)))
shapes = lambda x: sorted({s.data.shape for s in x.addressable_shards})
print(json.dumps(dict(
    devices=trainer.layout.mesh.size,
    laser=shapes(carry.env_state.obs["laser"]), ring=shapes(carry.buffer.frames["laser"]),
    ou=shapes(carry.ou), history=shapes(carry.buffer.history["laser"]), episodes=shapes(carry.buffer.episode),
    params_replicated=all(x.sharding.is_fully_replicated for x in jax.tree_util.tree_leaves(carry.train_state)),
    collectives=sorted(set(re.findall(r"= \S+ (all-reduce|all-gather|all-to-all|collective-permute)\(",
                                      trainer.chunk.lower(carry, np.int32(0)).compile().as_text()))))))
"""


def _env(devices: int = 1, **extra) -> dict:
  env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROC", "JAX_PROCESS"))}
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]  # conftest's
  env.update(MUJOCO_GL="egl", XLA_FLAGS=" ".join(flags + ([TWO_DEVICES] if devices == 2 else [])))
  env.update(extra)
  return env


def _start(root, name: str, args, devices: int = 1, script: str = TRAIN, **env) -> subprocess.Popen:
  """A subprocess whose stdout and stderr go to ROOT/NAME.log (read by _finish)."""
  log = open(os.path.join(root, f"{name}.log"), "w")
  proc = subprocess.Popen(
    [sys.executable, "-c", script] + [str(a) for a in args],
    stdout=log,
    stderr=subprocess.STDOUT,
    env=_env(devices, **env),
    text=True,
  )
  proc.log_path = log.name
  log.close()
  return proc


def _finish(proc: subprocess.Popen, timeout: float = 420) -> tuple:
  """(exit status, output) of a _start'ed process; killed after `timeout` seconds."""
  try:
    proc.wait(timeout=timeout)
  except subprocess.TimeoutExpired:
    proc.kill()
    proc.wait()
  with open(proc.log_path) as f:
    return proc.returncode, f.read()


def _rows(run_dir):
  with open(os.path.join(run_dir, "metrics.csv")) as f:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _assert_same_run(rows, ref, exact: bool = False):
  """Warm-up rows equal to float32 rounding, the row with updates identical or equal to RTOL (module docstring)."""
  assert [r["env_steps"] for r in rows] == [r["env_steps"] for r in ref] == ["800", "1600", "2400"]
  for row, want_row in zip(rows[:2], ref[:2]):
    assert row.keys() == want_row.keys()
    for key, want in want_row.items():
      if want in ("", "nan") or key == "seed":
        assert row[key] == want, key
      else:
        np.testing.assert_allclose(float(row[key]), float(want), rtol=1e-6, atol=0, err_msg=key)
  if exact:
    assert rows[2] == ref[2]
  for key, want in ref[2].items():
    if want == "":  # eval_* (no evaluation episode here)
      assert rows[2][key] == "", key
    else:
      np.testing.assert_allclose(float(rows[2][key]), float(want), rtol=RTOL, atol=1e-7, err_msg=key)


ASYNC_STEPS = ["--steps", 4 * CHUNK]  # learning from env step 2000 (in chunk 3), as in the synchronous run


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The parallel training runs: 1 device, 2 devices (stopped after the warm-up, resumed later), 2 processes,
  asynchronous (stopped after chunk 3; the uninterrupted run is started by its test)."""
  root = tmp_path_factory.mktemp("devices")
  address = f"127.0.0.1:{_free_port()}"
  steps = ["--steps", 3 * CHUNK]
  procs = dict(
    one=_start(root, "one", SMOKE + steps + ["--out", root / "one"]),
    two=_start(root, "two", SMOKE + steps + ["--devices", 2, "--out", root / "two"], devices=2, CTRL_C_AFTER_CHUNK="2"),
    proc0=_start(
      root,
      "proc0",
      SMOKE + steps + ["--out", root / "proc0"],
      JAX_COORDINATOR_ADDRESS=address,
      JAX_NUM_PROCESSES="2",
      JAX_PROCESS_ID="0",
    ),
    proc1=_start(
      root,
      "proc1",
      SMOKE + steps + ["--out", root / "proc1", "--coordinator", address, "--num-processes", 2, "--process-id", 1],
      CTRL_C_AFTER_CHUNK="3",
    ),
    async_part=_start(
      root,
      "async_part",
      SMOKE + ASYNC_STEPS + ["--asynchronous", "--out", root / "async_part"],
      devices=2,
      CTRL_C_AFTER_CHUNK="3",
    ),
  )
  yield root, procs
  for proc in procs.values():
    if proc.poll() is None:
      proc.kill()
      proc.wait()


def test_two_devices_train_like_one_and_their_checkpoint_resumes_on_one(runs):
  """A 2-device run stopped by Ctrl-C after the warm-up continues on 1 device (default --devices)
  exactly as the 1-device run, and on 2 devices to RTOL of it."""
  root, procs = runs
  code, out = _finish(procs["two"])
  assert code == 130 and "on 2 device(s)" in out, out[-3000:]
  assert len(_rows(root / "two")) == 2
  shutil.copytree(root / "two", root / "two_on_two")
  more = ["--steps", 3 * CHUNK]
  on_one = _start(root, "two_on_one", ["--resume", root / "two"] + more)
  on_two = _start(root, "two_on_two", ["--resume", root / "two_on_two", "--devices", 2] + more, devices=2)
  for proc, where in ((procs["one"], "on 1 device(s)"), (on_one, "on 1 device(s)"), (on_two, "on 2 device(s)")):
    code, out = _finish(proc)
    assert code == 0 and where in out, out[-3000:]
  ref = _rows(root / "one")
  _assert_same_run(_rows(root / "two"), ref, exact=True)
  _assert_same_run(_rows(root / "two_on_two"), ref)


def test_sharded_layout_and_data_parallel_update(tmp_path):
  """Each device holds 4 of the 8 envs and their replay ring (start histories included); parameters are replicated; the
  compiled chunk all-reduces (gradients, batch statistics) and never gathers envs, ring or minibatch."""
  code, out = _finish(_start(tmp_path, "layout", [], devices=2, script=LAYOUT))
  assert code == 0, out[-3000:]
  found = json.loads(out.strip().splitlines()[-1])
  assert found["devices"] == 2
  assert found["laser"] == [[1, 4, 4, 19]] and found["ou"] == [[1, 4, 2]]
  assert found["ring"] == [[1, 2000, 4, 19]]
  assert found["history"] == [[1, 2000 // 128, 4, 3, 19]] and found["episodes"] == [[1, 2000, 4]]  # HISTORY_EVERY 128
  assert found["params_replicated"]
  assert found["collectives"] == ["all-reduce"], found["collectives"]


def test_two_processes_train_together_and_only_process_0_writes(runs):
  """Process 0 (JAX_* variables) and 1 (flags) train one run like the 1-device one; process 1's
  Ctrl-C after the last chunk makes both stop with status 130; process 1 writes nothing."""
  root, procs = runs
  (code0, out0), (code1, out1) = _finish(procs["proc0"]), _finish(procs["proc1"])
  assert code0 == 130 and code1 == 130, (out0[-2000:], out1[-2000:])
  assert "on 2 device(s) of 2 processes" in out0
  assert os.path.isfile(root / "proc0" / "checkpoint.npz")
  assert not os.path.exists(root / "proc1")  # process 1 was given its own --out: it writes nothing
  code, out = _finish(procs["one"])
  assert code == 0, out[-3000:]
  _assert_same_run(_rows(root / "proc0"), _rows(root / "one"))


def test_asynchronous_run_learns_and_resumes_bit_for_bit(runs):
  """--asynchronous acts on cpu:0 and learns on cpu:1; a run stopped by Ctrl-C after chunk 3 (its
  checkpoint flushes the chunk's steps into the replay) and resumed gives the uninterrupted run's rows.
  The uninterrupted run starts once the stopped one has compiled (and cached) their programs."""
  root, procs = runs
  code, out = _finish(procs["async_part"])
  assert code == 130 and "acting and" in out and "learning (asynchronous)" in out, out[-3000:]
  assert len(_rows(root / "async_part")) == 3
  args = SMOKE + ASYNC_STEPS + ["--asynchronous", "--out", root / "async_full"]
  procs["async_full"] = _start(root, "async_full", args, devices=2)  # the fixture ends it if a check fails
  code, out = _finish(_start(root, "async_resumed", ["--resume", root / "async_part"] + ASYNC_STEPS, devices=2))
  assert code == 0, out[-3000:]
  code, out = _finish(procs["async_full"])
  assert code == 0, out[-3000:]
  full = _rows(root / "async_full")
  assert _rows(root / "async_part") == full
  losses = [float(r["critic_loss"]) for r in full]
  assert np.isnan(losses[:2]).all() and np.isfinite(losses[2:]).all() and min(losses[2:]) > 0, losses
  assert json.load(open(root / "async_full" / "config.json"))["asynchronous"] is True


def test_asynchronous_needs_two_devices(tmp_path):
  proc = subprocess.run(
    [
      sys.executable,
      "-m",
      "mjx_racer.cli",
      "train",
      "--config",
      "smoke",
      "--asynchronous",
      "--out",
      str(tmp_path / "run"),
    ],
    capture_output=True,
    text=True,
    timeout=120,
    env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=1"),
  )
  lines = [l for l in proc.stderr.splitlines() if l.strip() and "warp" not in l]
  assert proc.returncode == 2 and len(lines) == 1, proc.stderr
  assert "asynchronous needs 2 local devices (an actor and a learner), found 1" in lines[0]
  assert not (tmp_path / "run").exists()


BAD_SETTINGS = [
  (["--asynchronous", "--devices", "2"], "--devices does not apply to an asynchronous run"),
  (["--devices", "3"], "--devices must be between 1 and the 2 available device(s), got 3"),
  (["--devices", "0"], "--devices must be between 1 and the 2 available device(s), got 0"),
  (["--devices", "2", "--num-envs", "5"], "num_envs (5) must be divisible by the device count 2"),
  (["--devices", "2", "--batch-size", "63"], "batch_size (63) must be divisible by the device count 2"),
  (["--coordinator", "127.0.0.1:9"], "missing --num-processes"),
  (["--coordinator", "127.0.0.1:9", "--num-processes", "2", "--process-id", "2"], "--process-id must be in"),
]


BAD_SETTINGS_SCRIPT = r"""
import contextlib, io, json, sys
from mjx_racer import cli
out, settings = sys.argv[1], json.loads(sys.argv[2])
for i, argv in enumerate(settings):
  err = io.StringIO()
  with contextlib.redirect_stderr(err):
    code = cli.main(["train", "--config", "smoke", "--out", f"{out}/run{i}"] + argv)
  print("RESULT", json.dumps([code, err.getvalue()]))
"""


def test_bad_device_settings_exit_2_with_one_line(tmp_path):
  """`mjx-racer train` on 2 devices with each bad setting (one interpreter tries them all, one after
  the other): status 2, one stderr line, no run folder."""
  argvs = [argv for argv, _ in BAD_SETTINGS]
  code, out = _finish(
    _start(tmp_path, "bad", [tmp_path, json.dumps(argvs)], devices=2, script=BAD_SETTINGS_SCRIPT), timeout=120
  )
  assert code == 0, out[-3000:]
  results = [json.loads(line[len("RESULT ") :]) for line in out.splitlines() if line.startswith("RESULT ")]
  assert len(results) == len(BAD_SETTINGS), out[-3000:]
  for i, ((status, stderr), (argv, needle)) in enumerate(zip(results, BAD_SETTINGS)):
    lines = [l for l in stderr.splitlines() if l.strip() and "warp" not in l]
    assert status == 2, (argv, stderr)
    assert len(lines) == 1 and needle in lines[0], (argv, stderr)
    assert not (tmp_path / f"run{i}").exists(), argv
