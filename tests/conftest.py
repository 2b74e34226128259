"""Shared fixtures: a few environments compiled once per session, and pose surgery helpers.

Compiling an MJX step takes tens of seconds on the CPU, so every test that needs
one shares these session-scoped jitted functions with a fixed batch size:
- `tiny`: the 'tiny' track with all three sensors and TINY_OPTIONS, raw env, jit(vmap(reset/step));
- `oval`: the 'oval' track, laser only, random starts, wrapped for training with
  brax's EpisodeWrapper (3 steps), VmapWrapper and AutoResetWrapper.
Poses are placed by replacing qpos/qvel in a reset state (dataclasses.replace on
the pipeline_state's mjx Data) and stepping once with a zero action.
"""

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen mujoco.Renderer, before mujoco is imported
# The suite is mostly compilation. XLA's older CPU fusion emitters compile a training chunk in
# about 60% of the time of the default ones at about the same run time, and LLVM's optimization
# level 1 (XLA's default is 3) takes another quarter off; its programs run slower (the camera env
# about 3x), which the suite's short runs hardly feel (see docs/results-history.md;
# `python -m experiments.compile_times` measures both). Set before JAX starts; subprocesses of the
# tests inherit them.
FAST_COMPILE = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=1")
for _flag in FAST_COMPILE:
  if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

BATCH = 16  # one batch size for every compiled step, so nothing compiles twice
OVAL_EPISODE = 3
TINY_OPTIONS = dict(max_steps=500, stall_steps=20)  # not the defaults: the termination tests see them


# The slowest modules first, slowest to fastest (their summed test times in a suite run), so that
# pytest-xdist (2 workers, one file per worker at a time, files handed out in this order by
# --no-loadscope-reorder) starts the longest at once and the shorter ones fill in around them.
# The first two are the longest under `make test-all` and nearly all slow, so under `make test`
# they take seconds; the rest are ordered by their time under `make test`. The modules not named
# here take a few seconds to about 25 s each.
SLOW_FIRST = (
  "test_experiments.py",
  "test_devices.py",
  "test_agents.py",
  "test_train.py",
  "test_env.py",
  "test_gym.py",
  "test_camera_free.py",
  "test_shared_encoder.py",
  "test_replay.py",
  "test_networks.py",
  "test_evaluate.py",
  "test_physics.py",
  "test_reliability.py",
  "test_policy.py",
  "test_bench.py",
)


def pytest_collection_modifyitems(items):
  rank = lambda item: next((i for i, name in enumerate(SLOW_FIRST) if item.path.name == name), len(SLOW_FIRST))
  items.sort(key=rank)  # stable: the order inside each module is kept


@dataclasses.dataclass
class Compiled:
  """An env with its jitted reset/step and how often each was traced."""

  env: object  # the raw RacerEnv
  wrapped: object  # what reset/step belong to (the raw env or its wrappers)
  reset: object  # jit: keys (BATCH, 2) -> batched State
  step: object  # jit: (batched State, actions (BATCH, 2)) -> batched State
  traces: dict


def _compile(env, wrapped, batched: bool) -> Compiled:
  traces = {"reset": 0, "step": 0}

  def reset(keys):
    traces["reset"] += 1
    return jax.vmap(wrapped.reset)(keys) if batched else wrapped.reset(keys)

  def step(state, action):
    traces["step"] += 1
    return jax.vmap(wrapped.step)(state, action) if batched else wrapped.step(state, action)

  return Compiled(env, wrapped, jax.jit(reset), jax.jit(step), traces)


@pytest.fixture(scope="session")
def tiny():
  from mjx_racer import make_env

  env = make_env("tiny", **TINY_OPTIONS)
  return _compile(env, env, batched=True)


@pytest.fixture(scope="session")
def oval():
  from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

  from mjx_racer import make_env

  env = make_env("oval", sensors=("laser",), random_start=True)
  wrapped = AutoResetWrapper(VmapWrapper(EpisodeWrapper(env, episode_length=OVAL_EPISODE, action_repeat=1)))
  return _compile(env, wrapped, batched=False)


@pytest.fixture(scope="session")
def tiny_reset_state(tiny):
  return tiny.reset(jax.random.split(jax.random.PRNGKey(0), BATCH))


def keys(seed: int):
  return jax.random.split(jax.random.PRNGKey(seed), BATCH)


def unbatch(tree, i: int):
  """Entry i of a batched pytree, as NumPy (indexing jax arrays would compile one gather per leaf shape)."""
  return jax.tree.map(lambda x: np.asarray(x)[i], tree)


@dataclasses.dataclass
class Poses:
  """Car poses relative to the centerline, one per batch entry."""

  index: np.ndarray  # centerline sample index (N,)
  lateral: np.ndarray  # m, + left (N,)
  yaw_error: np.ndarray  # rad, car yaw minus tangent heading (N,)
  speed: np.ndarray  # forward speed along the car's heading, m/s (N,)


def random_poses(track, n: int, seed: int, lateral_frac=0.9, yaw_deg=60.0, speed=0.0) -> Poses:
  """On-track poses: |lateral| <= lateral_frac * half width, |yaw error| <= yaw_deg."""
  rng = np.random.default_rng(seed)
  u = lambda lim: rng.uniform(-lim, lim, n)
  return Poses(
    rng.integers(0, len(track.s), n),
    u(lateral_frac * 0.5 * track.width),
    np.radians(u(yaw_deg)),
    np.full(n, float(speed)),
  )


def place(state, env, poses: Poses):
  """Returns a copy of a batched brax State with the car of entry b at poses[b].

  The chassis is planar: qpos[:3] is (x, y, yaw). Batch entries beyond len(poses)
  keep their pose. Wheels spin to match the speed.
  The centerline bookkeeping (s, and the projector's index hint if the state has
  one) is set to the new position's sample.
  """
  from mjx_racer.sim import scene as scene_lib

  tr, m = env.track, env.scene.physics
  rs = state.pipeline_state
  qpos, qvel = np.array(rs.data.qpos, np.float64), np.array(rs.data.qvel, np.float64)
  s = np.array(rs.s, np.float64)
  spin = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"spin_{w}")] for w in ("fl", "fr", "rl", "rr")]
  for b in range(len(poses.index)):
    i = poses.index[b]
    xy = tr.xy[i] + poses.lateral[b] * tr.normal[i]
    yaw = tr.heading[i] + poses.yaw_error[b]
    qpos[b, :3] = xy[0], xy[1], yaw
    qvel[b] = 0.0
    qvel[b, :2] = poses.speed[b] * np.array([np.cos(yaw), np.sin(yaw)])
    qvel[b, spin] = poses.speed[b] / scene_lib.WHEEL_RADIUS
    s[b] = tr.s[i]
  data = rs.data.replace(qpos=jnp.asarray(qpos, rs.data.qpos.dtype), qvel=jnp.asarray(qvel, rs.data.qvel.dtype))
  fields = {"data": data, "s": jnp.asarray(s, rs.s.dtype)}
  if hasattr(rs, "track_index"):  # the projector's search hint must follow the teleported car
    fields["track_index"] = jnp.asarray(poses_index_full(rs.track_index, poses.index), rs.track_index.dtype)
  rs = dataclasses.replace(rs, **fields)
  return state.replace(pipeline_state=rs)


def poses_index_full(current, index):
  out = np.array(current)
  out[: len(index)] = index
  return out


def zeros_action():
  return jnp.zeros((BATCH, 2))


def train_run(tmp_path_factory, config, track_json, name: str) -> str:
  """Trains `config` on `track_json` into a fresh folder (config.json written by loop.run) and
  returns the folder: the run that policy and evaluation tests load."""
  from mjx_racer.training import config as config_lib, loop

  run_dir = str(tmp_path_factory.mktemp(name))
  record = config_lib.run_record(config, track_json, "smoke")
  assert loop.run(config, track_json, run_dir, record=record) == 0
  return run_dir
