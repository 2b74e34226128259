"""Gymnasium adapter: the racing environment as a `gymnasium.vector.VectorEnv` and a `gymnasium.Env`.

    envs = mjx_racer.gym.make_vector_env("training", ("physical", "laser"), num_envs=64)
    obs, info = envs.reset(seed=0)                  # obs: dict of (64, ...) NumPy arrays
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

    env = mjx_racer.gym.make_env("training", ("physical", "laser"))   # one car, e.g. for SB3

The vector env runs `jax.jit(jax.vmap(env.reset / env.step))` of the brax env
and hands NumPy arrays to the host. Observations are a `spaces.Dict` keyed by
sensor; the action is [steer, accel] in [-1, 1]^2. Autoreset follows Gymnasium
1.x (`metadata["autoreset_mode"]`): NEXT_STEP (default), SAME_STEP (the final
observation in `info["final_obs"]`) or DISABLED (reset with
`options={"reset_mask": mask}`). `info` holds the env's metrics (progress,
laps, lap_time, off_track, ...), one (num_envs,) array each with its `_name`
mask; wrap with `gymnasium.wrappers.vector.RecordEpisodeStatistics` for
returns and lengths.

Layouts (`layout=`): "stacked" (default) keeps the env's arrays, laser (4, 19) and camera
(4, H, W, 3), frames first; "flat" gives the laser as one vector (76,) and the camera as one
image (H, W, 12), the 4 frames' RGB as 12 channels (frame-major, as the networks stack them);
"flat-chw" the camera channels first, (12, H, W). The flat layouts are what Stable-Baselines3
expects: its `check_env` then gives no warning, and its `MultiInputPolicy` reads the camera with a
CNN and the rest with an MLP (`mjx_racer.sb3`). "vector" makes every entry one vector, the camera
(H * W * 12,) in the "flat" image's order: for libraries whose Dict support concatenates the
entries, such as sbx, whose `MultiInputPolicy` then reads the raw pixels with its MLP.

Seeding: `reset(seed=s)` gives sub-environment i the JAX key `PRNGKey(s + i)`,
like Gymnasium's SyncVectorEnv, so it matches `make_env(...).reset(seed=s + i)`.
Every later episode of sub-environment i, by `reset()` or by autoreset, takes
the next key of its own chain. Host code only: nothing here runs inside jit
except the closures of `make_batch_fns`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Sequence, Tuple, Union

try:  # an optional extra: `import mjx_racer` never needs it
  import gymnasium
  from gymnasium import spaces
  from gymnasium.vector import AutoresetMode, VectorEnv
  from gymnasium.vector.utils import batch_space
except ImportError as e:
  raise ImportError("mjx_racer.gym needs gymnasium, an optional extra: pip install 'mjx_racer[gym]'") from e

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from mjx_racer.sim.env import make_env as make_brax_env
from mjx_racer.sim.spec import ACTION_SIZE, SENSORS
from mjx_racer.types import PRNGKey

SEED_LIMIT = 2**32  # JAX's PRNGKey takes a uint32 seed here
LAYOUTS = ("stacked", "flat", "flat-chw", "vector")
"""Observation layouts of the adapters (module docstring)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
  """The device-side state of the vector env."""

  keys: PRNGKey  # (N, 2) each sub-environment's key chain, for its next episode
  env_state: State  # the batched brax State


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepOutput:
  """What goes back to the host after a reset or a step."""

  obs: Dict[str, jax.Array]  # per sensor (N, ...)
  reward: jax.Array  # (N,) float32
  terminated: jax.Array  # (N,) bool: the episode ended (off track, backwards, stalled, ...)
  truncated: jax.Array  # (N,) bool: the episode hit max_steps
  metrics: Dict[str, jax.Array]  # per name (N,)


class BatchFns(NamedTuple):
  """Pure batched functions of one brax env (jit them at the edge)."""

  keys_from_seeds: Callable  # seeds (N,) uint32 -> keys (N, 2)
  reset: Callable  # keys (N, 2) -> (Batch, StepOutput)
  step: Callable  # (Batch, actions (N, 2)) -> (Batch, StepOutput)
  select: Callable  # (mask (N,) bool, new Batch, old Batch) -> (Batch, StepOutput): new where mask


def make_batch_fns(env: Env) -> BatchFns:
  """Builds the batched reset / step / select closures over one unbatched brax env."""

  def output(state: State) -> StepOutput:
    truncated = state.info["truncation"] > 0
    return StepOutput(
      obs=state.obs,
      reward=state.reward,
      terminated=(state.done > 0) & ~truncated,
      truncated=truncated,
      metrics=state.metrics,
    )

  def reset(keys: PRNGKey) -> Tuple[Batch, StepOutput]:
    key_pairs = jax.vmap(jax.random.split)(keys)  # (N, 2, 2)
    keys_next, keys_episode = key_pairs[:, 0], key_pairs[:, 1]
    state = jax.vmap(env.reset)(keys_episode)
    return Batch(keys_next, state), output(state)

  def step(batch: Batch, actions: jax.Array) -> Tuple[Batch, StepOutput]:
    state = jax.vmap(env.step)(batch.env_state, actions)
    return dataclasses.replace(batch, env_state=state), output(state)

  def select(mask: jax.Array, new: Batch, old: Batch) -> Tuple[Batch, StepOutput]:
    pick = lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)
    batch = jax.tree.map(pick, new, old)
    return batch, output(batch.env_state)

  return BatchFns(jax.vmap(jax.random.PRNGKey), reset, step, select)


def observation_space(env: Env) -> spaces.Dict:
  """The Dict space of one observation: physical (10,) float32, laser (4, 19) float32 in
  [0, lidar_range], camera (4, H, W, 3) uint8; only the env's sensors."""
  bounds = {
    "physical": (-np.inf, np.inf, np.float32),
    "laser": (0.0, env.lidar_range, np.float32),
    "camera": (0, 255, np.uint8),
  }
  sizes = dict(env.observation_size)
  unknown = [k for k in sizes if k not in bounds]
  if unknown:
    raise ValueError(f"observation {unknown[0]!r} has no Gymnasium space; known sensors: {', '.join(SENSORS)}")
  return spaces.Dict(
    {k: spaces.Box(bounds[k][0], bounds[k][1], tuple(shape), bounds[k][2]) for k, shape in sizes.items()}
  )


def check_layout(layout) -> str:
  """layout if it is one of LAYOUTS, else ValueError."""
  if layout not in LAYOUTS:
    raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
  return layout


def _camera_shape(layout: str, frames: int, h: int, w: int, rgb: int) -> tuple:
  """One camera observation's shape in a layout other than "stacked" (module docstring)."""
  return {"flat-chw": (frames * rgb, h, w), "vector": (h * w * frames * rgb,)}.get(layout, (h, w, frames * rgb))


def layout_space(space: spaces.Dict, layout: str) -> spaces.Dict:
  """The Dict space of one observation in `layout` (see layout_obs)."""
  if layout == "stacked":
    return space
  boxes = dict(space.spaces)
  if "laser" in boxes:
    box = boxes["laser"]
    boxes["laser"] = spaces.Box(0.0, float(box.high.max()), (int(np.prod(box.shape)),), box.dtype)
  if "camera" in boxes:
    boxes["camera"] = spaces.Box(0, 255, _camera_shape(layout, *boxes["camera"].shape), np.uint8)
  return spaces.Dict(boxes)


def layout_obs(obs: Dict[str, np.ndarray], layout: str) -> Dict[str, np.ndarray]:
  """Batched observations (N, ...) in `layout`: the laser (N, 4 * 19), the camera (N, H, W, 4 * 3),
  (N, 4 * 3, H, W) or (N, H * W * 4 * 3), channel f * 3 + c holding colour c of frame f; "stacked"
  leaves them."""
  if layout == "stacked":
    return obs
  out = dict(obs)
  if "laser" in out:
    out["laser"] = out["laser"].reshape(len(out["laser"]), -1)
  if "camera" in out:
    n, *frame_shape = out["camera"].shape
    order = (0, 1, 4, 2, 3) if layout == "flat-chw" else (0, 2, 3, 1, 4)
    out["camera"] = out["camera"].transpose(order).reshape((n, *_camera_shape(layout, *frame_shape)))
  return out


def action_space() -> spaces.Box:
  """[steer, accel] in [-1, 1]^2, float32."""
  return spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float32)


class RacerVectorEnv(VectorEnv):
  """`num_envs` cars of one brax env (e.g. `mjx_racer.make_env(...)`), batched on the device."""

  def __init__(
    self,
    env: Env,
    num_envs: int,
    autoreset_mode: Union[str, AutoresetMode] = AutoresetMode.NEXT_STEP,
    layout: str = "stacked",
  ):
    self.num_envs = check_num_envs(num_envs)
    self.autoreset_mode = check_autoreset_mode(autoreset_mode)
    self.layout = check_layout(layout)
    self.metadata = {"render_modes": [], "autoreset_mode": self.autoreset_mode}
    self.env = env
    self.single_observation_space = layout_space(observation_space(env), self.layout)
    self.single_action_space = action_space()
    self.observation_space = batch_space(self.single_observation_space, self.num_envs)
    self.action_space = batch_space(self.single_action_space, self.num_envs)
    self._fns = BatchFns(*(jax.jit(f) for f in make_batch_fns(env)))
    self._batch: Optional[Batch] = None
    self._ended = np.zeros(self.num_envs, bool)  # NEXT_STEP: these reset at the next step

  def reset(
    self, *, seed: Union[int, Sequence[int], None] = None, options: Optional[Dict[str, Any]] = None
  ) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """Resets all sub-environments, or those of `options["reset_mask"]` ((num_envs,) bool).

    Args:
      seed: None (continue each key chain; the first time, seeds from `self.np_random`),
        an int s (sub-environment i gets s + i) or num_envs ints.
    Returns:
      (obs dict of (num_envs, ...) arrays, info of metrics).
    """
    mask = self._reset_mask(options)
    keys = self._start_keys(seed)  # validates the seed first
    if isinstance(seed, (int, np.integer)):
      super().reset(seed=int(seed))
    batch, out = self._fns.reset(keys)
    if mask is not None:
      batch, out = self._fns.select(mask, batch, self._batch)
    self._batch = batch
    self._ended = self._ended & ~mask if mask is not None else np.zeros(self.num_envs, bool)
    host = jax.device_get(out)
    return self._obs(host.obs), metric_info(host.metrics)

  def step(self, actions) -> Tuple[Dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, Dict[str, Any]]:
    """Steps every car; actions (num_envs, 2). Returns obs, rewards, terminations, truncations, info."""
    if self._batch is None:
      raise gymnasium.error.ResetNeeded("call reset() before step()")
    batch, out = self._fns.step(self._batch, check_actions(actions, (self.num_envs, ACTION_SIZE)))
    if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._ended.any():
      fresh, _ = self._fns.reset(self._batch.keys)
      batch, out = self._fns.select(self._ended, fresh, batch)
    host = jax.device_get(out)
    obs, info = self._obs(host.obs), metric_info(host.metrics)
    ended = host.terminated | host.truncated
    if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
      fresh, _ = self._fns.reset(batch.keys)
      batch, out_reset = self._fns.select(ended, fresh, batch)
      host_reset = jax.device_get(out_reset)
      final = obs
      obs, info = self._obs(host_reset.obs), metric_info(host_reset.metrics)
      info.update(final_info(obs=final, metrics=host.metrics, ended=ended))
    self._batch, self._ended = batch, ended
    return (obs, np.asarray(host.reward, np.float64), np.array(host.terminated), np.array(host.truncated), info)

  def _obs(self, obs) -> Dict[str, np.ndarray]:
    return _copy_obs(layout_obs(obs, self.layout))

  def _start_keys(self, seed) -> PRNGKey:
    if seed is None and self._batch is not None:
      return self._batch.keys
    if seed is None:
      seed = int(self.np_random.integers(0, SEED_LIMIT - self.num_envs + 1))
    return self._fns.keys_from_seeds(check_seeds(seed, self.num_envs))

  def _reset_mask(self, options) -> Optional[np.ndarray]:
    options = dict(options or {})
    mask = options.pop("reset_mask", None)
    if options:
      raise ValueError(f"unknown reset option {next(iter(options))!r}; allowed: reset_mask")
    if mask is None:
      return None
    if self._batch is None:
      raise ValueError("reset_mask needs a full reset first: call reset() without it")
    mask = np.asarray(mask)
    if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
      raise ValueError(f"reset_mask must be a ({self.num_envs},) bool array, got {mask.dtype} {mask.shape}")
    return mask


class RacerGymEnv(gymnasium.Env):
  """One car as a `gymnasium.Env` (a RacerVectorEnv of one, without autoreset)."""

  metadata = {"render_modes": []}

  def __init__(self, env: Env, layout: str = "stacked"):
    self._vector = RacerVectorEnv(env, 1, AutoresetMode.DISABLED, layout)
    self.env = env
    self.observation_space = self._vector.single_observation_space
    self.action_space = self._vector.single_action_space

  def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
    """Returns (obs dict, info of metrics); the same seed gives the same episode."""
    super().reset(seed=seed)
    if options and "reset_mask" in options:
      raise ValueError("reset_mask is for the vector env; a single env always resets whole")
    obs, info = self._vector.reset(seed=seed, options=options)
    return _first(obs), _first_info(info)

  def step(self, action):
    """Steps the car; action (2,). Returns obs, reward, terminated, truncated, info."""
    actions = check_actions(action, (ACTION_SIZE,))[None]
    obs, reward, terminated, truncated, info = self._vector.step(actions)
    return _first(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), _first_info(info)


def metric_info(metrics: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
  """Gymnasium's vector info layout: each metric (N,) with its `_name` mask (all True)."""
  info = {}
  for name, value in metrics.items():
    info[name] = np.array(value)
    info[f"_{name}"] = np.ones(len(info[name]), bool)
  return info


def final_info(obs: Dict[str, np.ndarray], metrics: Dict[str, np.ndarray], ended: np.ndarray) -> Dict[str, Any]:
  """SAME_STEP's `final_obs` (object array of obs dicts, None where not ended) and `final_info`."""
  final_obs = np.full(len(ended), None, dtype=object)
  for i in np.flatnonzero(ended):
    final_obs[i] = {k: v[i] for k, v in obs.items()}
  info = {}
  for name, value in metrics.items():
    info[name] = np.where(ended, value, np.zeros_like(value))
    info[f"_{name}"] = ended.copy()
  return {"final_obs": final_obs, "_final_obs": ended.copy(), "final_info": info, "_final_info": ended.copy()}


def check_num_envs(num_envs) -> int:
  """num_envs as an int >= 1, or ValueError."""
  if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
    raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
  return int(num_envs)


def check_autoreset_mode(mode) -> AutoresetMode:
  """An AutoresetMode from itself or its value ("NextStep", "SameStep", "Disabled"), or ValueError."""
  if isinstance(mode, AutoresetMode):
    return mode
  allowed = ", ".join(m.value for m in AutoresetMode)
  try:
    return AutoresetMode(mode)
  except ValueError:
    raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {allowed}, got {mode!r}") from None


def check_seeds(seed, num_envs: int) -> np.ndarray:
  """Per-sub-environment seeds (num_envs,) uint32 from an int s (s + i) or a sequence of ints."""
  is_int = lambda x: isinstance(x, (int, np.integer)) and not isinstance(x, bool)
  if is_int(seed):
    seeds = [int(seed) + i for i in range(num_envs)]
  elif isinstance(seed, (list, tuple, np.ndarray)) and all(is_int(s) for s in seed):
    seeds = [int(s) for s in seed]
  else:
    raise ValueError(f"seed must be None, an int or a sequence of {num_envs} ints, got {seed!r}")
  if len(seeds) != num_envs:
    raise ValueError(f"seed lists one seed per sub-environment: expected {num_envs}, got {len(seeds)}")
  if min(seeds) < 0 or max(seeds) >= SEED_LIMIT:
    raise ValueError(f"seeds must lie in [0, 2**32); got {seed!r} for {num_envs} sub-environment(s)")
  return np.asarray(seeds, np.uint32)


def check_actions(actions, shape: Tuple[int, ...]) -> np.ndarray:
  """Actions as float32 of the given shape, or ValueError (values are clipped by the env)."""
  try:
    actions = np.asarray(actions, np.float32)
  except (TypeError, ValueError):
    raise ValueError(f"actions must be numbers of shape {shape}, got {type(actions).__name__}") from None
  if actions.shape != shape:
    raise ValueError(f"actions must have shape {shape} ([steer, accel] per car), got {actions.shape}")
  return actions


def _copy_obs(obs) -> Dict[str, np.ndarray]:
  return {k: np.array(v) for k, v in obs.items()}  # fresh, writable arrays for every call


def _first(obs: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
  return {k: v[0] for k, v in obs.items()}


def _first_info(info: Dict[str, Any]) -> Dict[str, float]:
  return {k: float(v[0]) for k, v in info.items() if not k.startswith("_")}


def make_vector_env(
  track,
  sensors: Sequence[str] = SENSORS,
  num_envs: int = 1,
  *,
  autoreset_mode: Union[str, AutoresetMode] = AutoresetMode.NEXT_STEP,
  layout: str = "stacked",
  **env_options,
) -> RacerVectorEnv:
  """Builds a Gymnasium vector env of `num_envs` cars.

  Args:
    track: a shipped track name, a path to a track JSON file, a dict or a Track.
    sensors: any non-empty subset of ("physical", "laser", "camera"): the Dict space's keys.
    num_envs: sub-environments, an int >= 1.
    autoreset_mode: a gymnasium.vector.AutoresetMode (or its value); NEXT_STEP by default.
    layout: one of LAYOUTS (module docstring); "stacked" by default.
    **env_options: fields of mjx_racer.EnvConfig (max_steps, random_start, image_size, ...).
  Returns:
    A gymnasium.vector.VectorEnv; observations are dicts of (num_envs, ...) NumPy arrays.
  """
  num_envs = check_num_envs(num_envs)
  mode = check_autoreset_mode(autoreset_mode)
  layout = check_layout(layout)
  return RacerVectorEnv(make_brax_env(track, sensors, **env_options), num_envs, mode, layout)


def make_env(track, sensors: Sequence[str] = SENSORS, *, layout: str = "stacked", **env_options) -> RacerGymEnv:
  """Builds one car as a gymnasium.Env (what Stable-Baselines3 wraps); arguments as make_vector_env."""
  return RacerGymEnv(make_brax_env(track, sensors, **env_options), check_layout(layout))
