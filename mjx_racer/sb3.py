"""Stable-Baselines3 adapter: the batched cars as an SB3 `VecEnv`, for SB3 and sbx as they are.

    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import VecMonitor
    envs = VecMonitor(mjx_racer.sb3.make_vec_env("training", ("physical", "laser"), num_envs=8))
    SAC("MultiInputPolicy", envs).learn(20_000)

Built on `mjx_racer.gym.RacerVectorEnv` with SAME_STEP autoreset, with SB3's semantics: `reset()`
returns the observations alone; `step_wait()` returns (obs, rewards, dones, infos) with
dones = terminated | truncated; where a car's episode ended, its obs is the first of the next
episode, and its info holds the last one's `terminal_observation` and `TimeLimit.truncated`
(the episode hit max_steps without ending otherwise). Every info holds the env's metrics of that
step (progress, laps, lap_time, off_track, ...), floats. `seed(s)` (what SB3's `set_random_seed`
calls) seeds the next `reset()`: car i gets `s + i`, as with `mjx_racer.gym`. Observations use the
"flat" layout by default (laser (76,), camera (64, 64, 12)): SB3's `check_env` accepts it without
warnings and `MultiInputPolicy` reads the camera with its CNN. All cars share one brax env, so the
per-car attribute calls (`get_attr`, `set_attr`, `env_method`) act on it as a whole.

`evaluate_model(model, sensors)` drives a trained model from the held-out standing starts of
`mjx-racer eval`, episode for episode, so that its laps compare with a run's.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

try:  # an optional extra: `import mjx_racer` never needs it
  from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as e:
  raise ImportError("mjx_racer.sb3 needs stable-baselines3, an optional extra: pip install 'mjx_racer[sb3]'") from e

import numpy as np
from brax.envs.base import Env

from mjx_racer import gym as racer_gym
from mjx_racer.evaluation import sweep
from mjx_racer.sim.env import make_env as make_brax_env
from mjx_racer.sim.spec import SENSORS


class RacerSB3VecEnv(VecEnv):
  """`num_envs` cars of one brax env as a Stable-Baselines3 VecEnv (module docstring)."""

  def __init__(self, env: Env, num_envs: int, layout: str = "flat"):
    self._vector = racer_gym.RacerVectorEnv(env, num_envs, racer_gym.AutoresetMode.SAME_STEP, layout)
    self.env = env
    self._actions: Optional[np.ndarray] = None
    super().__init__(self._vector.num_envs, self._vector.single_observation_space, self._vector.single_action_space)

  def reset(self) -> Dict[str, np.ndarray]:
    """Resets every car (with the seeds of the last `seed()` call, if any); returns the obs dict."""
    if any(self._options):
      raise ValueError(f"the racer env takes no reset options, got {self._options[0]!r}")
    seeds = self._seeds
    if any(s is None for s in seeds) and not all(s is None for s in seeds):
      raise ValueError(f"seed every car or none, got seeds {seeds}")
    obs, info = self._vector.reset(seed=None if seeds[0] is None else [int(s) for s in seeds])
    self.reset_infos = per_env_infos(info, self.num_envs)
    self._reset_seeds()
    self._reset_options()
    return obs

  def step_async(self, actions: np.ndarray) -> None:
    self._actions = np.asarray(actions)

  def step_wait(self):
    """Steps every car with the actions of `step_async`; returns (obs, rewards, dones, infos)."""
    if self._actions is None:
      raise RuntimeError("step_wait() needs step_async(actions) first")
    actions, self._actions = self._actions, None
    obs, reward, terminated, truncated, info = self._vector.step(actions)
    dones = terminated | truncated
    infos = per_env_infos(info, self.num_envs)
    for i in np.flatnonzero(dones):
      infos[i] = {k: float(v[i]) for k, v in info["final_info"].items() if not k.startswith("_")}
      infos[i]["terminal_observation"] = info["final_obs"][i]
      infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
    return obs, reward.astype(np.float32), dones, infos

  def close(self) -> None:
    self._vector.close()

  def get_attr(self, attr_name: str, indices=None) -> List[Any]:
    """The brax env's attribute, once per car of `indices`; `render_mode` is None (no rendering)."""
    value = None if attr_name == "render_mode" else getattr(self.env, attr_name)
    return [value] * len(self._indices(indices))

  def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
    if len(self._indices(indices)) != self.num_envs:
      raise ValueError("the cars share one env: set_attr applies to all of them or none")
    setattr(self.env, attr_name, value)

  def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> List[Any]:
    """Calls the shared brax env's method once and returns its result once per car of `indices`."""
    result = getattr(self.env, method_name)(*method_args, **method_kwargs)
    return [result] * len(self._indices(indices))

  def env_is_wrapped(self, wrapper_class, indices=None) -> List[bool]:
    """No gymnasium wrapper sits under the cars (VecMonitor counts the episodes itself)."""
    return [False] * len(self._indices(indices))

  def _indices(self, indices) -> Sequence[int]:
    if indices is None:
      return range(self.num_envs)
    return [indices] if isinstance(indices, (int, np.integer)) else list(indices)


def per_env_infos(info: Dict[str, Any], num_envs: int) -> List[Dict[str, float]]:
  """SB3's list of per-car info dicts from a Gymnasium vector info (each metric a (num_envs,) array)."""
  metrics = {k: v for k, v in info.items() if not k.startswith("_") and k not in ("final_obs", "final_info")}
  return [{k: float(v[i]) for k, v in metrics.items()} for i in range(num_envs)]


def make_vec_env(
  track, sensors: Sequence[str] = SENSORS, num_envs: int = 1, *, layout: str = "flat", **env_options
) -> RacerSB3VecEnv:
  """Builds an SB3 VecEnv of `num_envs` cars.

  Args:
    track: a shipped track name, a path to a track JSON file, a dict or a Track.
    sensors: any non-empty subset of ("physical", "laser", "camera").
    num_envs: cars, an int >= 1.
    layout: one of mjx_racer.gym.LAYOUTS; "flat" by default (what SB3's policies expect).
    **env_options: fields of mjx_racer.EnvConfig (max_steps, random_start, ...).
  """
  num_envs = racer_gym.check_num_envs(num_envs)
  layout = racer_gym.check_layout(layout)
  return RacerSB3VecEnv(make_brax_env(track, sensors, **env_options), num_envs, layout)


def evaluate_model(
  model,
  sensors: Sequence[str],
  tracks: Sequence[str] = ("training",),
  *,
  layout: str = "flat",
  episodes: int = 8,
  failures: str = "none",
  key: int = 0,
  max_steps: int = 2500,
  env_options: Optional[Mapping] = None,
  deterministic: bool = True,
  log: Callable = sweep.print_stderr,
) -> dict:
  """Drives an SB3 or sbx model (anything with SB3's `predict`) from `mjx-racer eval`'s starts.

  Episode e of seed `key` starts standing at the same centerline point as episode e of
  `mjx-racer eval RUN --seed KEY` (sweep.evaluate_host), and runs up to max_steps (cpu-default's
  eval_max_steps: 2500) without exploration noise.

  Args:
    model: the trained model; it is given observations in `layout`, as in training.
    sensors: the sensors it was trained on.
    tracks: track names or paths.
    layout: one of mjx_racer.gym.LAYOUTS, the one it was trained with.
    episodes, failures, key, max_steps: as `mjx-racer eval` (failed sensors read zeros).
    env_options: EnvConfig fields of its training env (physics and sensor settings).
    deterministic: SB3's predict flag (the policy's mean action).
    log: progress printer.
  Returns:
    sweep.evaluate's dict with one seed: result["tracks"][track]["0"][subset]["raw"]["laps"][0].
  """
  layout = racer_gym.check_layout(layout)

  def predict(obs: Dict[str, np.ndarray]) -> np.ndarray:
    return model.predict(racer_gym.layout_obs(obs, layout), deterministic=deterministic)[0]

  return sweep.evaluate_host(
    predict,
    sensors,
    tracks,
    episodes,
    failures=failures,
    key=key,
    max_steps=max_steps,
    log=log,
    env_options=env_options,
  )
