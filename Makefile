# mjx_racer: `make train` and `make test` set everything up on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export JAX_COMPILATION_CACHE_DIR ?= $(abspath $(VENV))/jax-cache
export MUJOCO_GL ?= egl

.PHONY: setup train test test-all test-sb3 wheel-test lint format bench experiments experiments-quick bench-gpu clean

# uv installs the dependencies (the same versions pip resolves from pyproject.toml) in a quarter of
# pip's time (22 s against 92 s for a fresh `make setup` on an idle 2-core machine); where uv cannot be
# installed or reach the index, pip does it (--no-compile). Neither writes .pyc files for them:
# Python writes those of the modules a command imports, once, so PYTHONDONTWRITEBYTECODE is not
# passed on (with it, every process would compile them again).
unexport PYTHONDONTWRITEBYTECODE
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	($(BIN)/pip install --quiet uv && $(BIN)/uv pip install --quiet --python $(BIN)/python -e ".[dev]") \
	  || $(BIN)/pip install --quiet --no-compile -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# NAF + Sensor Dropout on all three sensors, its best evaluated policy distilled into every
# sub-policy; the physical sub-policy learns from a policy of the physical sensor alone, trained
# first (runs/physical, kept for later runs), on that policy's own replay ring; the distillation
# leaves the camera's convolutions as they are
# (docs/sensor-dropout.md#frozen-camera-convolutions---distill-frozen-camera-and-what-make-train-runs).
# It writes its 0.8 GB checkpoint at the end only (and on Ctrl-C), not every 32k env steps.
train: $(STAMP) runs/physical/checkpoint.npz
	$(BIN)/mjx-racer train --config cpu-naf --distill-config-teachers physical=runs/physical \
	  --distill-teacher-rings --distill-ring-steps 1 --distill-frozen camera --checkpoint-every 0 --out runs/default

runs/physical/checkpoint.npz: | $(STAMP)
	$(BIN)/mjx-racer train --config cpu-default --sensors physical --gamma 0.999 --batch-size 128 \
	  --updates-per-step 4 --out runs/physical

# Two pytest-xdist workers, one test file at a time each: the suite is mostly XLA compilation,
# which runs on one core per program. --no-loadscope-reorder hands out the files in the order
# tests/conftest.py collects them (the slowest first) instead of xdist's most-tests-first, which
# started the two slowest files last. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2
PYTEST = $(BIN)/python -m pytest tests $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder)

# `make test` (CI) skips the tests marked slow: the end-to-end runs (the experiments pipeline, the
# multi-device and multi-process runs, training to completion) and the others over about 20 s.
# `make test-all` runs every test; run it before a release and after changing training or evaluation.
test: $(STAMP) lint
	$(PYTEST) -m "not slow"

test-all: $(STAMP) lint
	$(PYTEST)

# Stable-Baselines3 and sbx for real (tests/test_sb3.py, skipped by `make test`): a venv of its own with
# the sb3 extra, whose torch (the build PyPI serves, with CUDA) makes it about 6.4 GB; not run by CI
# (docs/sb3.md). The import check first, so that the target cannot pass by skipping the tests.
SB3_VENV := .venv-sb3
$(SB3_VENV)/.installed: pyproject.toml
	$(PY) -m venv $(SB3_VENV)
	($(SB3_VENV)/bin/pip install --quiet uv && $(SB3_VENV)/bin/uv pip install --quiet --python $(SB3_VENV)/bin/python -e ".[dev,sb3]") \
	  || $(SB3_VENV)/bin/pip install --quiet --no-compile -e ".[dev,sb3]"
	touch $@

test-sb3: $(SB3_VENV)/.installed
	$(SB3_VENV)/bin/python -c "import stable_baselines3, sbx"
	$(SB3_VENV)/bin/python -m pytest tests/test_sb3.py

# The package as a user installs it (.ci/wheel_test.sh): the wheel in a fresh venv, run from a folder
# outside the clone (track show, the API, a tiny train and eval). CI runs it after `make test`.
wheel-test:
	PY=$(PY) bash .ci/wheel_test.sh

# One code style (pyproject's [tool.ruff]): `make format` rewrites, `make lint` (part of `make test`) checks.
LINT_PATHS := mjx_racer tests experiments
lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)

format: $(STAMP)
	$(BIN)/ruff format $(LINT_PATHS)
	$(BIN)/ruff check --fix $(LINT_PATHS)

bench: $(STAMP)
	$(BIN)/mjx-racer bench --json results/bench.json

# The GPU check: one short script. Installs the CUDA build of JAX (from local wheels in .whl/ when
# present, e.g. on a machine without network), then the env throughput at 1k-8k envs and the
# cpu-default training run's wall time. About 5-8 minutes on one H100.
GPU_VENV := .venv-gpu
bench-gpu:
	$(PY) -m venv $(GPU_VENV)
	$(GPU_VENV)/bin/pip install --quiet $(if $(wildcard .whl/*.whl),--no-index --find-links .whl) -e ".[cuda]"
	$(GPU_VENV)/bin/mjx-racer bench --sweep 1024,4096,8192 --skip native,learn --json results/bench_gpu.json
	rm -rf runs/bench-gpu-train
	$(GPU_VENV)/bin/mjx-racer train --config cpu-default --out runs/bench-gpu-train
	@tail -n 1 runs/bench-gpu-train/metrics.csv | cut -d, -f2,3 | sed 's/^/cpu-default on the GPU: env_steps,wall_time_s = /'

# The paper's 8 experiments and results/REPORT.md: hours on the CPU (full profile) or minutes (quick).
experiments: $(STAMP)
	$(BIN)/pip install --quiet -e ".[dev,experiments]"
	$(BIN)/python -m experiments.run_all --profile full

experiments-quick: $(STAMP)
	$(BIN)/python -m experiments.run_all --profile quick

clean:
	rm -rf $(VENV) runs results
