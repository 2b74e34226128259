"""Tests of training on several devices and processes (sharding.make_mesh, `--devices`, jax.distributed).

XLA_FLAGS must be set before JAX starts, so every run here is a subprocess: the CPU
is split into 2 host devices (--xla_force_host_platform_device_count=2), or two
processes of one device each meet through jax.distributed on localhost. Five
interpreters in all: three workers (one of 1 device, two of 2) that each run their
jobs one after the other (`mjx-racer train` in process, or a script; an interpreter
costs seconds of start-up and tracing, and a resumed run reuses the trainer jitted
for the same config), and the two processes of the distributed run. A resumed run
is never resumed in the worker that trained it. The jobs start when the first test
needs them; the workers run in parallel.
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
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # docs/commands.md: `make test-all`

TWO_DEVICES = "--xla_force_host_platform_device_count=2"
CHUNK = 800  # env steps per chunk of the smoke preset (100 steps x 8 envs); warm-up ends at 2000
TIMING = ("wall_time_s", "steps_per_s")
RTOL = 1e-4

SETUP = r"""
import dataclasses, signal
from mjx_racer.training import loop, presets
SMOKE, RUN = presets.PRESETS["smoke"], loop.run
def configure(stop, rows=True):
  # the smoke preset with a metrics row per chunk and no evaluation episode (its compile is slow)
  # when rows, else as shipped; as if Ctrl-C came after chunk `stop` (checkpoint, exit 130), 0 = never
  presets.PRESETS["smoke"] = dataclasses.replace(SMOKE, log_every=800, eval_every=0) if rows else SMOKE
  hook = lambda c: c == stop and signal.raise_signal(signal.SIGINT)
  loop.run = (lambda *a, **kw: RUN(*a, on_chunk=hook, **kw)) if stop > 0 else RUN
"""
TRAIN = (
  SETUP
  + r"""
import os, sys
from mjx_racer import cli
configure(int(os.environ.get("CTRL_C_AFTER_CHUNK", 0)))
sys.exit(cli.main(["train"] + sys.argv[1:]))
"""
)
WORKER = (
  SETUP
  + r"""
import json, os, sys, traceback
from mjx_racer import cli
for line in sys.stdin:  # a job a line: {"log", "argv", "stop"} or {"log", "argv", "script"}
  job = json.loads(line)
  sys.stdout.flush(), sys.stderr.flush()
  saved = os.dup(1), os.dup(2)
  with open(job["log"], "w") as out, open(job["log"] + ".err", "w") as err:
    os.dup2(out.fileno(), 1), os.dup2(err.fileno(), 2)  # everything the job writes, C++ included
    try:
      if "script" in job:
        configure(0, rows=False)
        sys.argv = ["-c"] + job["argv"]
        exec(compile(job["script"], "<script>", "exec"), {"__name__": "__main__"})
        code = 0
      else:  # TRAIN's setup; stop -1: the smoke preset as shipped
        configure(job["stop"], rows=job["stop"] >= 0)
        code = cli.main(job["argv"])
    except SystemExit as e:
      code = e.code if isinstance(e.code, int) else 1
    except BaseException:
      traceback.print_exc()
      code = 1
    finally:
      sys.stdout.flush(), sys.stderr.flush()
      os.dup2(saved[0], 1), os.dup2(saved[1], 2)
  with open(job["log"] + ".tmp", "w") as f:
    f.write(str(code))
  os.replace(job["log"] + ".tmp", job["log"] + ".status")
"""
)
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


class Worker:
  """A WORKER subprocess on `devices` host devices; its own output goes to ROOT/NAME.log."""

  def __init__(self, root, name: str, devices: int):
    self.root = root
    with open(os.path.join(root, f"{name}.log"), "w") as log:
      env = _env(devices)
      if devices == 1:  # stated: `train --asynchronous` would otherwise ask for a device per core
        env["XLA_FLAGS"] = f"{env['XLA_FLAGS']} --xla_force_host_platform_device_count=1".strip()
      self.proc = subprocess.Popen(
        [sys.executable, "-c", WORKER], stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=env, text=True
      )
    self.log_path = log.name

  def train(self, name: str, args, stop: int = 0, smoke: bool = True) -> str:
    """Queues `mjx-racer train ARGS` (TRAIN's smoke preset unless not `smoke`; Ctrl-C after chunk `stop`)."""
    return self._submit(name, ["train"] + list(args), stop=stop if smoke else -1)

  def script(self, name: str, script: str, args=()) -> str:
    """Queues a script run as `python -c SCRIPT ARGS`."""
    return self._submit(name, list(args), script=script)

  def _submit(self, name: str, argv, **job) -> str:
    log = os.path.join(self.root, f"{name}.log")
    self.proc.stdin.write(json.dumps(dict(job, log=log, argv=[str(a) for a in argv])) + "\n")
    self.proc.stdin.flush()
    return log

  def finish(self, log: str, timeout: float = 600) -> tuple:
    """(exit status, stdout + stderr) of a queued job, waiting up to `timeout` seconds; (None, the
    worker's output) if the worker died or the job did not end in time."""
    deadline = time.monotonic() + timeout
    while not os.path.exists(log + ".status"):
      if self.proc.poll() is not None or time.monotonic() > deadline:
        with open(self.log_path) as f:
          return None, f"job {log} did not finish; worker (status {self.proc.poll()}):\n{f.read()}"
      time.sleep(0.2)
    with open(log + ".status") as f, open(log) as out, open(log + ".err") as err:
      return int(f.read()), out.read() + err.read()

  def stderr(self, log: str) -> str:
    with open(log + ".err") as f:
      return f.read()

  def close(self):
    self.proc.stdin.close()
    try:
      self.proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
      self.proc.kill()
      self.proc.wait()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The workers and the training runs, started at once: on `one` (1 device) the 1-device run; on `two`
  (2 devices) the 2-device run, stopped after the warm-up and resumed later by the others; on `third`
  (2 devices) the asynchronous run stopped after chunk 3, then the uninterrupted one; the 2 processes."""
  root = tmp_path_factory.mktemp("devices")
  address = f"127.0.0.1:{_free_port()}"
  steps = ["--steps", 3 * CHUNK]
  workers = dict(one=Worker(root, "worker1", 1), two=Worker(root, "worker2", 2), third=Worker(root, "worker3", 2))
  jobs = dict(
    one=workers["one"].train("one", SMOKE + steps + ["--out", root / "one"]),
    two=workers["two"].train("two", SMOKE + steps + ["--devices", 2, "--out", root / "two"], stop=2),
    async_part=workers["third"].train(
      "async_part", SMOKE + ASYNC_STEPS + ["--asynchronous", "--out", root / "async_part"], stop=3
    ),
    async_full=workers["third"].train(
      "async_full", SMOKE + ASYNC_STEPS + ["--asynchronous", "--out", root / "async_full"]
    ),
  )
  procs = dict(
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
  )
  yield root, workers, jobs, procs
  for worker in workers.values():
    worker.close()
  for proc in procs.values():
    if proc.poll() is None:
      proc.kill()
      proc.wait()


def test_two_devices_train_like_one_and_their_checkpoint_resumes_on_one(runs):
  """A 2-device run stopped by Ctrl-C after the warm-up continues on 1 device (default --devices)
  exactly as the 1-device run, and on 2 devices to RTOL of it."""
  root, workers, jobs, _ = runs
  code, out = workers["two"].finish(jobs["two"])
  assert code == 130 and "on 2 device(s)" in out, out[-3000:]
  assert len(_rows(root / "two")) == 2
  shutil.copytree(root / "two", root / "two_on_two")
  more = ["--steps", 3 * CHUNK]
  on_one = workers["one"].train("two_on_one", ["--resume", root / "two"] + more)
  on_two = workers["third"].train("two_on_two", ["--resume", root / "two_on_two", "--devices", 2] + more)
  for worker, log, where in (
    (workers["one"], jobs["one"], "on 1 device(s)"),
    (workers["one"], on_one, "on 1 device(s)"),
    (workers["third"], on_two, "on 2 device(s)"),
  ):
    code, out = worker.finish(log)
    assert code == 0 and where in out, out[-3000:]
  ref = _rows(root / "one")
  _assert_same_run(_rows(root / "two"), ref, exact=True)
  _assert_same_run(_rows(root / "two_on_two"), ref)


def test_sharded_layout_and_data_parallel_update(runs):
  """Each device holds 4 of the 8 envs and their replay ring (start histories included); parameters are replicated; the
  compiled chunk all-reduces (gradients, batch statistics) and never gathers envs, ring or minibatch."""
  _, workers, _, _ = runs
  code, out = workers["two"].finish(workers["two"].script("layout", LAYOUT))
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
  root, workers, jobs, procs = runs
  (code0, out0), (code1, out1) = _finish(procs["proc0"]), _finish(procs["proc1"])
  assert code0 == 130 and code1 == 130, (out0[-2000:], out1[-2000:])
  assert "on 2 device(s) of 2 processes" in out0
  assert os.path.isfile(root / "proc0" / "checkpoint.npz")
  assert not os.path.exists(root / "proc1")  # process 1 was given its own --out: it writes nothing
  code, out = workers["one"].finish(jobs["one"])
  assert code == 0, out[-3000:]
  _assert_same_run(_rows(root / "proc0"), _rows(root / "one"))


def test_asynchronous_run_learns_and_resumes_bit_for_bit(runs):
  """--asynchronous acts on cpu:0 and learns on cpu:1; a run stopped by Ctrl-C after chunk 3 (its
  checkpoint flushes the chunk's steps into the replay) and resumed (in another worker) gives the
  uninterrupted run's rows. The uninterrupted run follows the stopped one in its worker."""
  root, workers, jobs, _ = runs
  code, out = workers["third"].finish(jobs["async_part"])
  assert code == 130 and "acting and" in out and "learning (asynchronous)" in out, out[-3000:]
  assert len(_rows(root / "async_part")) == 3
  resumed = workers["two"].train("async_resumed", ["--resume", root / "async_part"] + ASYNC_STEPS)
  code, out = workers["two"].finish(resumed)
  assert code == 0, out[-3000:]
  code, out = workers["third"].finish(jobs["async_full"])
  assert code == 0, out[-3000:]
  full = _rows(root / "async_full")
  assert _rows(root / "async_part") == full
  losses = [float(r["critic_loss"]) for r in full]
  assert np.isnan(losses[:2]).all() and np.isfinite(losses[2:]).all() and min(losses[2:]) > 0, losses
  assert json.load(open(root / "async_full" / "config.json"))["asynchronous"] is True


def test_asynchronous_needs_two_devices(runs, tmp_path):
  """`mjx-racer train --asynchronous` on 1 device (the 1-device worker, the preset as shipped): status 2,
  one stderr line, no run folder."""
  _, workers, _, _ = runs
  log = workers["one"].train(
    "async_one_device", ["--config", "smoke", "--asynchronous", "--out", tmp_path / "run"], smoke=False
  )
  code, out = workers["one"].finish(log, timeout=120)
  stderr = workers["one"].stderr(log)
  lines = [l for l in stderr.splitlines() if l.strip() and "warp" not in l]
  assert code == 2 and len(lines) == 1, out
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


def test_bad_device_settings_exit_2_with_one_line(runs, tmp_path):
  """`mjx-racer train` on 2 devices (the 2-device worker) with each bad setting, one after the other:
  status 2, one stderr line, no run folder."""
  _, workers, _, _ = runs
  argvs = [argv for argv, _ in BAD_SETTINGS]
  log = workers["two"].script("bad", BAD_SETTINGS_SCRIPT, [tmp_path, json.dumps(argvs)])
  code, out = workers["two"].finish(log, timeout=300)
  assert code == 0, out[-3000:]
  results = [json.loads(line[len("RESULT ") :]) for line in out.splitlines() if line.startswith("RESULT ")]
  assert len(results) == len(BAD_SETTINGS), out[-3000:]
  for i, ((status, stderr), (argv, needle)) in enumerate(zip(results, BAD_SETTINGS)):
    lines = [l for l in stderr.splitlines() if l.strip() and "warp" not in l]
    assert status == 2, (argv, stderr)
    assert len(lines) == 1 and needle in lines[0], (argv, stderr)
    assert not (tmp_path / f"run{i}").exists(), argv
