"""Batch evaluation of trained policies: one jitted, vmapped sweep per track.

    policies = [load_policy("runs/default", seed) for seed in range(3)]
    result = evaluate(policies, tracks=["training", "testing"], episodes=10, noise=[0.0, 0.5],
                      failures="all-subsets", key=jax.random.PRNGKey(0))
    result["tracks"]["testing"]["0.5"]["physical+laser"]["score"]["mean"]

The sweep of one track is one compiled program per group of episodes (row_groups):

  lax.scan over control steps (rollout.run)         # the episode, max_steps long, done-masked
    vmap over the run's seeds (their train states)
      vmap over configurations x noise levels x episodes (rollout's episode_step)
        act -> env.step -> add_noise -> fail_sensors

A large sweep groups its episodes by what they need (row_groups): those whose camera failed
step an env without the camera (no frame rendered, no convolution run), and the clean ones draw
no noise, at a fraction of the cost. The camera-free episodes come out the same to the bit; the
camera episodes to the float rounding of a smaller batch (docs/performance.md).

Episodes are deterministic (no exploration noise): they differ by their start
point on the centerline (random_start, seeded), their noise draws and, with
failures="random", the sensor subset that works. Episode e has the same key
(from `key` and e) under every configuration, noise level and seed, so the cells
of the table are paired comparisons. A failed sensor is switched off twice, as
in Sensor Dropout at test time: its observation reads zeros
(wrappers.fail_sensors) and the policy's mask drops and rescales its block.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from typing import Callable, Dict, Mapping, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import agents, sensor_dropout
from mjx_racer.learn.sensor_dropout import subset_name
from mjx_racer.sim import spec, wrappers
from mjx_racer.sim.env import make_env as make_racer_env
from mjx_racer.evaluation import rollout as rollout_lib
from mjx_racer.evaluation.policy import Policy
from mjx_racer.sim.track import load_track
from mjx_racer.training import config as config_lib
from mjx_racer.types import PRNGKey

FAILURE_MODES = ("none", "random", "all-subsets")
STARTS = ("random", "fixed")
_OUTCOMES = ("score", "laps", "progress", "off_track", "steps")
LONG_SWEEP_STEPS = 200_000  # env steps from which a sweep reports its progress along the scan
SPLIT_STEPS = 200_000
"""Env steps (seeds x episodes x max_steps) from which a sweep splits its episodes into compiled
programs by the env and the noise draws they need (row_groups)."""


def print_stderr(msg: str) -> None:
  """The sweeps' default progress printer."""
  print(msg, file=sys.stderr, flush=True)


def parse_noise(spec: Union[float, str, Mapping[str, float]], sensors: Sequence[str]) -> Dict[str, float]:
  """One noise level as {sensor: sigma} over all `sensors`.

  Args:
    spec: a number (the same sigma on every sensor, in each sensor's units: raw physical
      units, meters for the laser, 0..255 steps for the camera), a string of it, a string
      'laser=0.5,physical=0.1' (unnamed sensors get 0) or such a mapping.
    sensors: the policy's sensors.
  Returns:
    {sensor: sigma} for every sensor. Raises ValueError for a bad spec.
  """
  if isinstance(spec, str) and "=" in spec:
    pairs = [p.split("=", 1) for p in spec.split(",") if p]
    try:
      spec = {k.strip(): float(v) for k, v in pairs}
    except ValueError:
      raise ValueError(f"noise {spec!r}: expected SIGMA or sensor=SIGMA,... with numbers") from None
  if isinstance(spec, Mapping):
    bad = [k for k in spec if k not in sensors]
    if bad:
      raise ValueError(f"noise for sensor {bad[0]!r}, which the policy does not observe ({', '.join(sensors)})")
    sigma = {k: float(spec.get(k, 0.0)) for k in sensors}
  else:
    try:
      sigma = {k: float(spec) for k in sensors}
    except (TypeError, ValueError):
      raise ValueError(f"noise {spec!r}: expected SIGMA or sensor=SIGMA,... with numbers") from None
  wrong = [k for k, v in sigma.items() if not (math.isfinite(v) and v >= 0)]
  if wrong:
    raise ValueError(f"noise sigma for {wrong[0]!r} must be finite and >= 0, got {sigma[wrong[0]]}")
  return sigma


def noise_label(sigma: Mapping[str, float]) -> str:
  """'0.5' when every sensor has the same sigma, else 'laser=0.5,physical=0.1' (nonzero ones)."""
  values = set(sigma.values())
  if len(values) == 1:
    return f"{values.pop():g}"
  return ",".join(f"{k}={v:g}" for k, v in sigma.items() if v > 0)


def failure_masks(mode: str, sensors: Sequence[str], key: PRNGKey, episodes: int) -> np.ndarray:
  """Working-sensor masks per configuration and episode.

  Args:
    mode: 'none' (all sensors), 'all-subsets' (every non-empty subset, sensor_dropout's
      table order) or 'random' (one subset per episode from the uniform categorical over
      non-empty subsets, like SensorFailure(mode='random')).
    sensors: the M sensor names.
    key: PRNG key for 'random'.
    episodes: E.
  Returns:
    (C, E, M) bool: C = 1, 2^M - 1, 1 for the three modes.
  """
  m = len(sensors)
  if mode == "none":
    return np.ones((1, episodes, m), bool)
  if mode == "all-subsets":
    return np.repeat(sensor_dropout.dropping_configs(m)[:, None], episodes, axis=1)
  if mode == "random":
    probs = sensor_dropout.config_probs(m)
    return np.asarray(sensor_dropout.sample_masks(key, probs, episodes))[None]
  raise ValueError(f"failures must be one of {', '.join(FAILURE_MODES)}, got {mode!r}")


def policy_obs(
  key: PRNGKey,
  obs: dict,
  sensors: Sequence[str],
  mask: jax.Array,
  sigma: jax.Array,
  noisy: Optional[Sequence[str]] = None,
) -> dict:
  """What the policy sees: SensorNoise's noise, then SensorFailure's zeros.

  Args:
    key: PRNG key of this step's noise.
    obs: one unbatched obs dict.
    sensors: the M sensors, mask order.
    mask: (M,) bool, True = the sensor works.
    sigma: (M,) noise sigma per sensor, in its units.
    noisy: the sensors that get noise (static; None = all); skipping the rest saves the draws.
  Returns:
    The corrupted obs dict (same shapes and dtypes).
  """
  for i, name in enumerate(sensors):  # sensor i's draws depend on (key, i) only, not on which others are noisy
    if (noisy is None or name in noisy) and name in obs:  # a sensor the env leaves out reads zeros anyway
      obs = wrappers.add_noise(jax.random.fold_in(key, i), obs, {name: sigma[i]})
  return wrappers.fail_sensors(obs, sensors, mask)


def make_sweep(
  env,
  agent,
  sensors: Sequence[str],
  max_steps: int,
  progress: Optional[Callable] = None,
  noisy: Optional[Sequence[str]] = None,
) -> Callable:
  """The whole evaluation of one track as one pure function (jit it at the edge).

  Args:
    env: the racing env with max_steps = `max_steps` (so every episode is done by the end).
    agent: agents.Agent, or anything with its deterministic `act(train_state, obs, mask)`.
    sensors: the M sensors, mask order.
    max_steps: scan length (Python int).
    progress: host callback(step) called about 10 times along the scan (jax.debug.callback), or None.
    noisy: the sensors that may get noise (static; None = all); skipping the rest saves the draws.
  Returns:
    sweep(train_states (K, ...), keys (B, 2), masks (B, M) bool, sigmas (B, M)) ->
      {score, laps, progress, off_track, steps}: (K, B) arrays at each episode's done step.
  """
  # params of one episode: (train_state, mask (M,), sigma (M,))
  act = lambda params, state: agent.act(params[0], state.obs, params[1])
  observe = lambda params, key, obs: policy_obs(key, obs, sensors, params[1], params[2], noisy)
  episode = rollout_lib.make_rollout(env, act, observe)

  def eval_reset_one(key: PRNGKey, mask, sigma) -> rollout_lib.Episode:
    key_reset, key_noise, key_obs = jax.random.split(key, 3)
    state = env.reset(key_reset)
    return episode.start(state.replace(obs=policy_obs(key_obs, state.obs, sensors, mask, sigma, noisy)), key_noise)

  def sweep(train_states, keys, masks, sigmas):
    num_seeds = jax.tree_util.tree_leaves(train_states)[0].shape[0]
    carry = jax.vmap(eval_reset_one)(keys, masks, sigmas)
    carry = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_seeds,) + x.shape), carry)
    step_batch = jax.vmap(episode.step, in_axes=((None, 0, 0), 0))
    step_seeds = jax.vmap(step_batch, in_axes=((0, None, None), 0))
    final, _ = rollout_lib.run(step_seeds, (train_states, masks, sigmas), carry, max_steps, progress)
    return dict(score=final.ret, **{k: final.last[k] for k in ("laps", "progress", "off_track")}, steps=final.steps)

  return sweep


def _stats(values: np.ndarray) -> dict:
  return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def _cell(out: Dict[str, np.ndarray], names: Optional[Sequence[str]]) -> dict:
  """Summary of one table cell from outcome arrays of shape (K, E)."""
  cell = {"episodes": int(out["score"].size), "off_track": float(np.mean(out["off_track"]))}
  cell.update({k: _stats(out[k]) for k in ("score", "laps", "progress", "steps")})
  cell["raw"] = {k: np.asarray(out[k]).tolist() for k in _OUTCOMES}
  if names is not None:
    cell["raw"]["subset"] = [list(names)] * out["score"].shape[0]
  return cell


_COMPILED: dict = {}  # (track JSON, sensors, agent config, max_steps, start, shapes, ...) -> compiled sweep
_LOG: list = [print]  # where the compiled sweeps' progress goes (the latest evaluate call's log)


def eval_env(policy: Policy, track, max_steps: int, start: str = "random", sensors=None):
  """The env a sweep drives `policy` in: its run's env on `track` (None = the run's), standing starts
  at seeded random centerline points ('random') or the track's start ('fixed'); `sensors` = the
  ones the env observes (None = the run's)."""
  options = config_lib.eval_env_options(policy.config, start == "random", max_steps)
  return policy.make_env(track, sensors=sensors, **options)


def row_groups(
  masks: np.ndarray, sigmas: np.ndarray, sensors: Sequence[str], seeds: int, max_steps: int, split=None
) -> list:
  """[(rows, env sensors, noisy sensors)]: a sweep's rows (B,) grouped by what they need.

  Unsplit, every row steps the run's env and draws noise for each sensor that any row has
  noisy. Split, each group is one compiled program: the rows whose camera failed step an env
  without the camera, which renders no frame and leaves the policy's convolutions out (a
  failed camera's block is zeroed by the mask either way; networks' extract gives a sensor
  missing from the obs zero features), and each row draws noise only for the sensors its own
  noise level perturbs (a clean row draws none). Rendering, the camera's layers and the
  camera's noise draws are most of a step's cost. The camera-free rows come out the same to the
  bit; the camera rows to the float rounding of their smaller batch, which a long closed loop can
  grow (as any other change of the batch, such as pooling more seeds).

  Args:
    masks: (B, M) bool working-sensor masks of the rows; sigmas: (B, M) their noise.
    sensors: the M sensors, mask order.
    seeds, max_steps: the sweep's seeds and episode length.
    split: True / False forces either way; None = split when the sweep has at least
      SPLIT_STEPS env steps (seeds x B x max_steps); each group costs a compile.
  """
  masks, sigmas, sensors = np.asarray(masks, bool), np.asarray(sigmas), tuple(sensors)
  if split is None:
    split = seeds * masks.shape[0] * max_steps >= SPLIT_STEPS
  if not split:
    noisy = tuple(k for i, k in enumerate(sensors) if np.any(sigmas[:, i] > 0))
    return [(np.arange(masks.shape[0]), sensors, noisy)]
  groups: dict = {}
  for row, (mask, sigma) in enumerate(zip(masks, sigmas)):
    env = tuple(k for i, k in enumerate(sensors) if k != "camera" or mask[i] or len(sensors) == 1)
    noisy = tuple(k for i, k in enumerate(sensors) if sigma[i] > 0 and k in env)
    groups.setdefault((env, noisy), []).append(row)
  return [(np.asarray(rows), env, noisy) for (env, noisy), rows in groups.items()]


def _grouped(programs: Sequence[Callable], groups: list, rows: int) -> Callable:
  """One sweep over all `rows` rows, in row order, from the compiled programs of row_groups' groups."""

  def sweep(train_states, keys, masks, sigmas):
    out = {}
    for (group, _, _), program in zip(groups, programs):
      part = jax.device_get(program(train_states, keys[group], masks[group], sigmas[group]))
      for k, v in part.items():
        out.setdefault(k, np.zeros(v.shape[:1] + (rows,), v.dtype))[:, group] = v
    return out

  return sweep


def _compiled_sweep(
  policy: Policy,
  track,
  max_steps: int,
  start: str,
  args,
  show_steps: bool,
  noisy: tuple,
  log: Callable,
  env_sensors: Optional[tuple] = None,
):
  env = eval_env(policy, track, max_steps, start, env_sensors)
  shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(args))
  cache_key = (
    json.dumps(env.track.to_json(), sort_keys=True),
    policy.sensors,
    env.sensors,
    policy.config.agent,
    max_steps,
    start,
    shapes,
    show_steps,
    noisy,
  )
  if cache_key not in _COMPILED:
    agent = agents.make_agent(policy.config.agent, policy.sensors)
    name = env.track.name + ("" if env.sensors == policy.sensors else f" ({'+'.join(env.sensors)} env)")
    progress = (lambda t: _LOG[0](f"  {name}: step {int(t)}/{max_steps}")) if show_steps else None
    t0 = time.perf_counter()
    sweep = make_sweep(env, agent, policy.sensors, max_steps, progress, noisy)
    _COMPILED[cache_key] = jax.jit(sweep).lower(*args).compile()
    log(f"  {name}: compiled in {time.perf_counter() - t0:.1f} s")
  return env, _COMPILED[cache_key]


def _check(policies: Sequence[Policy], tracks, episodes, failures, max_steps, start) -> None:
  if not policies:
    raise ValueError("no policy to evaluate")
  if any(p.sensors != policies[0].sensors or p.config != policies[0].config for p in policies):
    raise ValueError("the policies to evaluate together must be seeds of the same run")
  _check_sweep(tracks, episodes, failures, max_steps, start)


def _check_sweep(tracks, episodes, failures, max_steps, start) -> None:
  checks = [
    (isinstance(episodes, int) and episodes >= 1, f"episodes must be an int >= 1, got {episodes!r}"),
    (failures in FAILURE_MODES, f"failures must be one of {', '.join(FAILURE_MODES)}, got {failures!r}"),
    (isinstance(max_steps, int) and max_steps >= 1, f"max_steps must be an int >= 1, got {max_steps!r}"),
    (start in STARTS, f"start must be one of {', '.join(STARTS)}, got {start!r}"),
    (len(tracks) >= 1, "no track to evaluate on"),
  ]
  for ok, msg in checks:
    if not ok:
      raise ValueError(msg)
  for track in tracks:  # every track file is checked before the first (slow) sweep
    if track is not None:
      load_track(track)


def evaluate(
  policies: Union[Policy, Sequence[Policy]],
  tracks: Sequence[Optional[str]] = (None,),
  episodes: int = 10,
  noise: Sequence = (0.0,),
  failures: str = "all-subsets",
  key: Optional[PRNGKey] = None,
  max_steps: Optional[int] = None,
  start: str = "random",
  log: Callable = print_stderr,
  show_steps: Optional[bool] = None,
  split: Optional[bool] = None,
) -> dict:
  """Evaluates policies (seeds of one run) over sensor configurations, noise levels and episodes.

  Args:
    policies: a Policy or several seeds of the same run (from policy.load_policy).
    tracks: track names / paths; None = the run's own track.
    episodes: E episodes per configuration, noise level and seed.
    noise: noise levels, each as parse_noise accepts (a number, 'laser=0.5', a mapping).
    failures: 'all-subsets' (the 2^M - 1 configurations), 'random' (one random subset fails
      per episode) or 'none' (all sensors).
    key: PRNG key (or int seed) of the episodes (starts, noise, random failures); None = 0.
    max_steps: episode length; None = the run's eval_max_steps.
    start: 'random' (seeded random point of the centerline) or 'fixed' (the track's start).
    log: host progress printer (one line per track, its compile time and speed).
    show_steps: also report the steps inside each sweep (jax.debug.callback; such programs
      miss JAX's persistent compilation cache); None = when a sweep has >= 200k env steps.
    split: one compiled program per group of episodes that need the same env and noise draws
      (row_groups: the camera-free ones render nothing, the clean ones draw no noise); None =
      when the sweep has SPLIT_STEPS env steps.
  Returns:
    {"sensors", "seeds", "episodes", "failures", "max_steps", "start", "noise": {label: {sensor: sigma}},
     "tracks": {track: {noise label: {subset name: cell}}}, "timing": {track: {...}}}; a cell holds
    "episodes" (count), "score"/"laps"/"progress"/"steps" {"mean", "std"} over seeds x episodes,
    "off_track" (fraction ending off track) and "raw" per-episode values (K lists of E).
    Subsets are named like 'physical+laser'; failures='random' has the one cell 'random'.
  """
  policies = [policies] if isinstance(policies, Policy) else list(policies)
  max_steps = policies[0].config.eval_max_steps if max_steps is None and policies else max_steps
  tracks = list(tracks)
  _check(policies, tracks, episodes, failures, max_steps, start)
  sensors = policies[0].sensors
  levels, labels = _noise_levels(noise, sensors)
  key_episodes, masks = _episode_plan(key, failures, sensors, episodes)
  _LOG[0] = log
  train_states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[p.train_state for p in policies])
  args = (train_states,) + _grid_args(masks, levels, sensors, key_episodes)
  total = len(policies) * masks.shape[0] * len(levels) * episodes
  steps_shown = total * max_steps >= LONG_SWEEP_STEPS if show_steps is None else bool(show_steps)
  groups = row_groups(np.asarray(args[2]), np.asarray(args[3]), sensors, len(policies), max_steps, split)

  def compiled(track):
    built = [
      _compiled_sweep(policies[0], track, max_steps, start, _rows(args, rows), steps_shown, noisy, log, env_sensors)
      for rows, env_sensors, noisy in groups
    ]
    return built[0][0], _grouped([program for _, program in built], groups, args[1].shape[0])

  header = dict(sensors=list(sensors), seeds=[p.seed for p in policies], episodes=episodes, failures=failures)
  header.update(max_steps=max_steps, start=start, noise=dict(zip(labels, levels)))
  return _sweep_tracks(header, tracks, compiled, args, masks, labels, log)


def _rows(args: tuple, rows: np.ndarray) -> tuple:
  """A sweep's (train_states, keys, masks, sigmas) for some of its rows."""
  train_states, *per_row = args
  return (train_states,) + tuple(x[rows] for x in per_row)


def _noise_levels(noise, sensors) -> tuple:
  """([{sensor: sigma}] per level, [label] per level) of evaluate's `noise` argument."""
  noise = [noise] if isinstance(noise, (int, float, str, Mapping)) else list(noise)
  levels = [parse_noise(n, sensors) for n in noise]
  labels = [noise_label(s) for s in levels]
  if not levels or len(set(labels)) != len(labels):
    raise ValueError(f"noise levels must be given and distinct, got {labels}")
  return levels, labels


def _episode_plan(key, failures: str, sensors, episodes: int) -> tuple:
  """(key of the episodes (2,), masks (C, E, M)) from the sweep's key (a PRNG key, an int seed or None = 0)."""
  key = jax.random.PRNGKey(0 if key is None else key) if key is None or isinstance(key, int) else key
  key_episodes, key_failures = jax.random.split(key)
  return key_episodes, failure_masks(failures, sensors, key_failures, episodes)


def _sweep_tracks(result: dict, tracks, compiled: Callable, args: tuple, masks, labels, log: Callable) -> dict:
  """Runs compiled(track) -> (env, sweep) on `args` for each track into result's tables and timings."""
  result = dict(result, tracks={}, timing={})
  seeds, levels, (c, episodes, _) = len(result["seeds"]), len(labels), masks.shape
  total, max_steps = seeds * c * levels * episodes, result["max_steps"]
  for track in tracks:
    log(
      f"eval {track or 'run track'}: {c} configuration(s) x {levels} noise level(s) x "
      f"{episodes} episode(s) x {seeds} seed(s), <= {max_steps} steps each"
    )
    env, sweep = compiled(track)
    t0 = time.perf_counter()
    out = jax.device_get(sweep(*args))
    wall = time.perf_counter() - t0
    log(f"  {env.track.name}: {total} episodes in {wall:.1f} s ({total / wall:.1f} episodes/s)")
    result["tracks"][env.track.name] = _table(out, masks, labels, result["sensors"], result["failures"])
    result["timing"][env.track.name] = dict(
      episodes=total, wall_s=wall, episodes_per_s=total / wall, env_steps_per_s=total * max_steps / wall
    )
  return result


@dataclasses.dataclass(frozen=True)
class HostAgent:
  """A sweep's agent whose actions come from a host function: a NumPy, PyTorch or other non-JAX
  policy, called through jax.pure_callback once per control step with every episode's obs at once.
  It is not given the mask: a host policy knows a failed sensor only by its zeros."""

  predict: Callable  # obs dict of (N, ...) NumPy arrays -> (N, 2) actions

  def act(self, train_state, obs: dict, mask: jax.Array) -> jax.Array:
    del train_state, mask
    ndims = {k: v.ndim for k, v in obs.items()}  # unbatched, as traced under the sweep's vmaps

    def host(obs):
      first = next(iter(obs))
      lead = obs[first].shape[: obs[first].ndim - ndims[first]]
      batch = {k: np.asarray(v).reshape((-1,) + v.shape[len(lead) :]) for k, v in obs.items()}
      return np.asarray(self.predict(batch), np.float32).reshape(lead + (2,))

    return jax.pure_callback(host, jax.ShapeDtypeStruct((2,), jnp.float32), obs, vmap_method="expand_dims")


def evaluate_host(
  predict: Callable,
  sensors: Sequence[str],
  tracks: Sequence[str] = ("training",),
  episodes: int = 8,
  noise: Sequence = (0.0,),
  failures: str = "none",
  key: Optional[PRNGKey] = None,
  max_steps: int = 2500,
  start: str = "random",
  log: Callable = print_stderr,
  env_options: Optional[Mapping] = None,
) -> dict:
  """Evaluates a host policy (not JAX: SB3, PyTorch, NumPy) as `evaluate` does a trained run.

  The episodes are evaluate's, key for key: with the same key, episodes, failures and tracks,
  episode e starts standing at the same centerline point and gets the same noise as episode e
  of `mjx-racer eval --seed KEY` for a run of the same env options. One compiled sweep per track
  steps every episode at once; `predict` is called once per control step.

  Args:
    predict: obs dict of (N, ...) NumPy arrays in the env's layout (mjx_racer.gym's "stacked")
      -> (N, 2) actions [steer, accel] in [-1, 1].
    sensors: the sensors it reads, any order of ("physical", "laser", "camera").
    tracks, episodes, noise, failures, key, max_steps, start, log: as `evaluate`; failed
      sensors read zeros (the policy gets no mask).
    env_options: EnvConfig fields of the env it was trained in (a run's: config.env_options);
      max_steps and the start's fields are the evaluation's own (a standing start, random or fixed).
  Returns:
    evaluate's dict, with one seed (0).
  """
  sensors = spec.canonical_sensors(sensors)
  tracks = list(tracks)
  _check_sweep(tracks, episodes, failures, max_steps, start)
  levels, labels = _noise_levels(noise, sensors)
  key_episodes, masks = _episode_plan(key, failures, sensors, episodes)
  args = (jnp.zeros((1,)),) + _grid_args(masks, levels, sensors, key_episodes)  # one "seed"
  noisy = tuple(k for k in sensors if any(level[k] > 0 for level in levels))
  options = dict(env_options or {}, max_steps=max_steps, random_start=start == "random", **config_lib.STANDING_START)

  def compiled(track):
    env = make_racer_env(track, sensors, **options)
    t0 = time.perf_counter()
    sweep = jax.jit(make_sweep(env, HostAgent(predict), sensors, max_steps, None, noisy)).lower(*args).compile()
    log(f"  {env.track.name}: compiled in {time.perf_counter() - t0:.1f} s")
    return env, sweep

  header = dict(sensors=list(sensors), seeds=[0], episodes=episodes, failures=failures)
  header.update(max_steps=max_steps, start=start, noise=dict(zip(labels, levels)))
  return _sweep_tracks(header, tracks, compiled, args, masks, labels, log)


def _grid_args(masks: np.ndarray, levels, sensors, key_episodes) -> tuple:
  """(keys (B, 2), masks (B, M), sigmas (B, M)) over B = C x L x E, E fastest."""
  c, e, m = masks.shape
  sigmas = np.array([[s[k] for k in sensors] for s in levels], np.float32)  # (L, M)
  grid = (c, len(levels), e, m)
  grid_masks = np.broadcast_to(masks[:, None], grid).reshape(-1, m)
  grid_sigmas = np.broadcast_to(sigmas[None, :, None], grid).reshape(-1, m)
  ep_keys = jax.vmap(lambda i: jax.random.fold_in(key_episodes, i))(jnp.arange(e))  # (E, 2): shared by all cells
  grid_keys = jnp.broadcast_to(ep_keys[None, None], (c, len(levels)) + ep_keys.shape).reshape(-1, ep_keys.shape[-1])
  return grid_keys, jnp.asarray(grid_masks), jnp.asarray(grid_sigmas)


def _table(out: dict, masks: np.ndarray, labels, sensors, failures: str) -> dict:
  """{noise label: {subset name: cell}} from the sweep's (K, B) outcome arrays."""
  c, e, _ = masks.shape
  out = {k: np.asarray(v).reshape(v.shape[0], c, len(labels), e) for k, v in out.items()}
  table = {}
  for j, label in enumerate(labels):
    table[label] = {}
    for i in range(c):
      cell_out = {k: v[:, i, j] for k, v in out.items()}
      if failures == "random":
        table[label]["random"] = _cell(cell_out, [subset_name(mk, sensors) for mk in masks[0]])
      else:
        table[label][subset_name(masks[i, 0], sensors)] = _cell(cell_out, None)
  return table


def format_table(result: dict) -> str:
  """The result as a plain-text table, one row per track x noise level x subset."""
  head = f"{'track':<10} {'noise':<8} {'sensors':<24} {'score':>18} {'laps':>12} {'progress m':>16} {'off-track':>9}"
  rows = [head, "-" * len(head)]
  pm = lambda s, w, p: f"{s['mean']:.{p}f} ± {s['std']:.{p}f}".rjust(w)
  for track, by_noise in result["tracks"].items():
    for label, cells in by_noise.items():
      for name, cell in cells.items():
        rows.append(
          f"{track:<10} {label:<8} {name:<24} {pm(cell['score'], 18, 1)} {pm(cell['laps'], 12, 2)} "
          f"{pm(cell['progress'], 16, 1)} {100 * cell['off_track']:>8.0f}%"
        )
  return "\n".join(rows)
