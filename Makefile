# mjx_racer: `make train` and `make test` set everything up on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export JAX_COMPILATION_CACHE_DIR ?= $(abspath $(VENV))/jax-cache
export MUJOCO_GL ?= egl

.PHONY: setup train test bench track-previews clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(BIN)/mjx-racer train --config cpu-default --out runs/default

test: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	$(BIN)/mjx-racer bench --json results/bench.json

clean:
	rm -rf $(VENV) runs results
