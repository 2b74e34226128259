#!/usr/bin/env bash
# The package as a user gets it: the wheel built from the clone's files, installed with the gym
# extra into a fresh venv (not editable, no system site packages; its dependencies linked from .venv
# when that satisfies them, see install below), then the command line and the
# API run from a folder outside the clone, so that nothing is read from the clone by a path.
# `make wheel-test` runs it; PY names the Python that makes the venv (default python3). A few
# minutes, most of them pip installing the dependencies and XLA compiling (docs/commands.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
unset PYTHONPATH

step() { printf '== %s (%ds)\n' "$1" "$SECONDS"; }
fail() { echo "wheel test: $1" >&2; exit 1; }

site() { "$1/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"; }
where() { "$1/bin/python" -c "import sys, sysconfig; print(sys.version, sysconfig.get_config_var('SOABI'))"; }

install() {
  local venv=$1 dir=$2
  step "the wheel from the tracked and untracked, not ignored files (no stale build/ folder)"
  mkdir "$dir/src"
  git ls-files -z --cached --others --exclude-standard | tar -cf - --ignore-failed-read --null -T - | tar -xf - -C "$dir/src"
  "$PY" -m venv "$venv"
  "$venv/bin/pip" wheel -qq --no-deps -w "$dir/dist" "$dir/src"
  local wheel
  wheel=$(ls "$dir"/dist/mjx_racer-*.whl)
  "$venv/bin/python" -m zipfile -l "$wheel" | grep 'mjx_racer/tracks/training.json' >/dev/null \
    || fail "$(basename "$wheel") has no mjx_racer/tracks/training.json"
  local deps_from=${WHEEL_TEST_DEPS_FROM-.venv}
  if [ -n "$deps_from" ] && [ -x "$deps_from/bin/python" ] && [ "$(where "$deps_from")" = "$(where "$venv")" ] \
    && "$venv/bin/python" .ci/link_deps.py "$wheel" gym "$(site "$deps_from")" "$(site "$venv")"; then
    # The dependencies `make test` has just installed into .venv from the same pyproject.toml, linked
    # (only those the wheel declares, with the gym extra, and theirs): pip installing them again took
    # about 60 of the test's 110-120 s. The wheel itself is installed by pip, not editable.
    # WHEEL_TEST_DEPS_FROM= (empty) has pip resolve and install them into the fresh venv instead.
    step "pip install --no-deps $(basename "$wheel"), then pip check"
    "$venv/bin/pip" install -qq --no-deps --no-compile "$wheel"
    "$venv/bin/pip" check || fail "the linked dependencies do not satisfy $(basename "$wheel")"
  else
    step "pip install $(basename "$wheel")[gym]"
    # --no-compile: no .pyc for the ~10k modules of the dependencies, a third fewer files to write and
    # delete; the first command writes those of the modules it imports (check unsets PYTHONDONTWRITEBYTECODE)
    "$venv/bin/pip" install -qq --no-compile "$wheel[gym]"
  fi
  rm -rf "$dir/src"  # the installed package alone from here on
}

check() {
  local bin=$1/bin
  mkdir "$2" && cd "$2"
  unset PYTHONDONTWRITEBYTECODE  # else every command compiles the 1.7k modules it imports again (5 s each)
  step "the installed package, not the clone"
  "$bin/python" -c "import mjx_racer as m, sys; print(m.__file__); sys.exit('site-packages' not in m.__file__)" \
    || fail "mjx_racer was not imported from the venv's site-packages"
  step "mjx-racer track show training"
  "$bin/mjx-racer" track show training --out training.png
  test -s training.png || fail "no preview written"
  step "the API: mjx_racer.make_env and mjx_racer.gym.make_env"
  "$bin/python" -c "
import mjx_racer, mjx_racer.gym
print('shipped tracks:', mjx_racer.shipped_tracks())
env = mjx_racer.make_env('training')
mjx_racer.gym.make_env('tiny', ('physical', 'laser'))
print('env on', env.track.name, 'with', env.action_size, 'actions')
"
  # Train and eval are mostly XLA compilation: the physical sensor alone, 8 hidden units and the test
  # suite's two compile-time XLA flags (tests/conftest.py) take them from 35 s and 21 s to 22 s and 14 s.
  export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1"
  step "a tiny mjx-racer train (2 chunks of 20 env steps: warm-up, then updates; no evaluation)"
  "$bin/mjx-racer" train --config smoke --sensors physical --hidden 8 --num-envs 2 --chunk-steps 10 --steps 40 \
    --warmup-steps 20 --buffer-capacity 40 --batch-size 4 --updates-per-step 1 --max-steps 20 --log-every 20 \
    --eval-every 0 --checkpoint-every 40 --out run
  test -s run/checkpoint.npz || fail "train wrote no checkpoint"
  "$bin/python" -c "
import csv, math, sys
last = list(csv.DictReader(open('run/metrics.csv')))[-1]
sys.exit(not math.isfinite(float(last['critic_loss'])))
" || fail "the second chunk made no update (no finite critic_loss in run/metrics.csv's last row)"
  step "mjx-racer eval (one episode of 5 steps)"
  "$bin/mjx-racer" eval run --episodes 1 --max-steps 5 --failures none --json eval.json
  test -s eval.json || fail "eval wrote no eval.json"
  step "the installed wheel passed"
}

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
install "$work/venv" "$work"
check "$work/venv" "$work/user"
