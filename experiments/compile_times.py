"""Where a training run's start-up time goes: tracing and XLA compilation of each program.

    python -m experiments.compile_times [RUN_NAME] [--out DIR]

Trains one run of the quick profile (default `ddpg-multi-sd`: DDPG, Sensor Dropout, all three
sensors on the tiny track) with `jax_log_compiles`, then prints, slowest first, the seconds
each program took to trace and to compile, and the env steps per second of 64 tiny-track envs
with the run's sensors and random actions (bench.env_rate: a lax.scan of 50 steps, best of 5). XLA flags come
from $XLA_FLAGS as usual, so the same command compares them, e.g.

    XLA_FLAGS=--xla_backend_optimization_level=1 JAX_COMPILATION_CACHE_DIR=$(mktemp -d) \\
        python -m experiments.compile_times

Use an empty compilation cache (as above): a cached program is not compiled again.
"""

import argparse
import logging
import re
import tempfile
import time

import jax

from experiments import common
from mjx_racer.bench import suite as bench
from mjx_racer.training import loop
from mjx_racer.sim.track import load_track

PATTERN = re.compile(r"Finished (tracing|XLA compilation of) (?:jit\()?(\w+)\)?.* in ([0-9.]+) sec")


class _Collect(logging.Handler):
  def __init__(self):
    super().__init__()
    self.rows = []

  def emit(self, record):
    m = PATTERN.search(record.getMessage())
    if m and float(m.group(3)) >= 0.05:
      self.rows.append(("trace" if m.group(1) == "tracing" else "compile", m.group(2), float(m.group(3))))


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("run", nargs="?", default="ddpg-multi-sd", help="a run of the quick profile")
  parser.add_argument("--out", help="run folder (default: a temporary one)")
  args = parser.parse_args(argv)
  specs = common.run_specs(common.QUICK)
  if args.run not in specs:
    parser.error(f"run must be one of {', '.join(specs)}, got {args.run!r}")
  config = common.train_config(common.QUICK, specs[args.run])
  handler, jax_log = _Collect(), logging.getLogger("jax")
  jax_log.addHandler(handler)
  jax_log.propagate = False  # collected, not printed
  jax.config.update("jax_log_compiles", True)
  jax_log.setLevel(logging.WARNING)
  t0 = time.perf_counter()
  with tempfile.TemporaryDirectory() as tmp:
    loop.run(config, load_track(config.track).to_json(), args.out or f"{tmp}/run")
  total = time.perf_counter() - t0
  jax.config.update("jax_log_compiles", False)
  jax_log.removeHandler(handler)
  jax_log.propagate = True
  print(f"{args.run}: loop.run took {total:.1f} s")
  for kind, name, seconds in sorted(handler.rows, key=lambda r: -r[2]):
    print(f"  {seconds:7.2f} s  {kind:7s}  {name}")
  rate, _ = bench.env_rate("tiny", config.sensors, n_envs=64, n_steps=50, repeats=5)
  print(f"env steps/s, 64 tiny-track envs, {','.join(config.sensors)}: {rate:,.0f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
