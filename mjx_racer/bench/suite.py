"""`mjx-racer bench`: the simulator (and learner) measured side by side in one run (host code).

Every figure is measured in this process, now, on this machine:
- env control steps/s, N envs, all sensors, random actions, on one device and
  sharded over all local devices (on a CPU: one device per core);
- camera frames/s and lidar scans/s on their own; the lidar's share of a step;
- a plain Python loop over native MuJoCo on the same scene (mj_step substeps +
  19 mj_ray + mujoco.Renderer 64x64 per control step), as a user would write it;
- physics alone: the env's MJX step (mjx_racer.sim.physics, with the tire forces of
  mjx_racer.sim.tires) vs mujoco.rollout
  on 2 threads stepping the same MjModel (native C cannot call our tire model, so
  rollout runs without it: a lower bound on the native cost), timed in turns;
- compile time of jitted reset plus step (compilation cache off).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from mjx_racer.sim import physics as physics_lib, spec, tires


def add_arguments(p) -> None:
  p.add_argument("--track", default="training", help="track name or JSON path (default: training)")
  p.add_argument("--num-envs", type=int, default=64, help="environments stepped together (default 64)")
  p.add_argument("--steps", type=int, default=20, help="control steps per timed jitted chunk (default 20)")
  p.add_argument("--repeats", type=int, default=10, help="timed chunks per figure, best is kept (default 10)")
  p.add_argument("--native-steps", type=int, default=60, help="control steps of the native Python loop")
  p.add_argument("--skip", default="", help="comma list of parts to skip: native,rollout,learn")
  p.add_argument(
    "--sweep",
    default="",
    help="comma list of extra batch sizes for env steps/s (e.g. 1024,4096,8192 on a GPU); all sensors, one device",
  )
  p.add_argument(
    "--eval-run",
    help="a multimodal run folder: also time `mjx-racer eval`'s sweep of its seeds (all subsets, "
    "clean and noisy), whole and split by what each episode needs, side by side",
  )
  p.add_argument("--eval-steps", type=int, default=50, help="episode length of the timed sweeps (default 50)")
  p.add_argument("--json", help="write the results here as JSON")


def _timed(fn, *args, repeats: int):
  import jax

  jax.block_until_ready(fn(*args))  # compile and warm up
  best = math.inf
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t)
  return best


def _rollout_fn(env, n_envs: int, n_steps: int, mesh=None):
  import jax
  from jax.sharding import PartitionSpec as P

  def rollout(state, key):
    def control_step(st, k):
      a = jax.random.uniform(k, (st.reward.shape[0], 2), minval=-1.0, maxval=1.0)
      return jax.vmap(env.step)(st, a), None

    state, _ = jax.lax.scan(control_step, state, jax.random.split(key[0], n_steps))
    return state

  reset = jax.vmap(env.reset)
  if mesh is None:
    return jax.jit(reset), jax.jit(rollout)
  spec = P(mesh.axis_names[0])
  shard = lambda f, ins: jax.jit(jax.shard_map(f, mesh=mesh, in_specs=ins, out_specs=spec, check_vma=False))
  return shard(reset, spec), shard(rollout, (spec, spec))


def env_rate(track, sensors, n_envs, n_steps, repeats, mesh=None, **options):
  """(env control steps/s of n_envs envs with random actions, best of `repeats` scans of n_steps
  after compiling, the env); mesh: shard the envs over its devices."""
  import jax
  from mjx_racer.sim.env import make_env

  env = make_env(track, sensors, **options)
  reset, roll = _rollout_fn(env, n_envs, n_steps, mesh)
  keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
  state = reset(keys)
  step_keys = jax.random.split(jax.random.PRNGKey(1), mesh.size if mesh is not None else 1)
  dt = _timed(roll, state, step_keys, repeats=repeats)
  return n_envs * n_steps / dt, env


def _sensor_rates(env, n_envs, n_frames, repeats):
  import jax
  import jax.numpy as jnp

  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n_envs))
  qpos, s = state.pipeline_state.data.qpos, state.pipeline_state.s
  out = {}
  for name in ("camera", "laser"):

    def frames(qpos, s, name=name):
      def one_frame(acc, i):
        laser, img = jax.vmap(env._sense)(qpos.at[:, 0].add(0.05 * i), s)
        x = img if name == "camera" else laser
        return acc + jnp.sum(x.reshape(n_envs, -1)[:, 7].astype(jnp.float32)), None

      return jax.lax.scan(one_frame, jnp.float32(0), jnp.arange(n_frames, dtype=jnp.float32))[0]

    out[name] = n_envs * n_frames / _timed(jax.jit(frames), qpos, s, repeats=repeats)
  return out


def _physics_rates(env, n_envs, n_steps, repeats, threads=2, mesh=None):
  import jax
  import jax.numpy as jnp
  import mujoco
  from mujoco import mjx
  from mujoco import rollout as mj_rollout

  m = env.scene.physics
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  mx = mjx.put_model(m, impl="jax")
  step = physics_lib.make_step(m, mx)  # the env's physics step
  dx = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_envs,) + x.shape), mjx.put_data(m, d, impl="jax"))
  ctrl = np.tile(np.array([0.0, 0.0, 0.8, 0.8, 0, 0, 0, 0]), (n_envs, 1))
  dx = dx.replace(ctrl=jnp.asarray(ctrl, jnp.float32))

  tire_forces = tires.make_tire_forces(m)

  def physics(dx):
    def substep(d, _):
      return jax.vmap(lambda x: step(x.replace(qfrc_applied=tire_forces(x.qpos, x.qvel))))(d), None

    return jax.lax.scan(substep, dx, None, length=n_steps)[0]

  if mesh is not None:
    from jax.sharding import PartitionSpec as P

    spec = P(mesh.axis_names[0])
    physics = jax.shard_map(physics, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    dx = jax.device_put(dx, jax.sharding.NamedSharding(mesh, spec))
  physics = jax.jit(physics)
  jax.block_until_ready(physics(dx))  # compile and warm up
  state = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
  mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
  init = np.tile(state, (n_envs, 1))
  controls = np.repeat(ctrl[:, None, :], n_steps * 10, axis=1)  # straight ahead: a stable 20 s
  datas = [mujoco.MjData(m) for _ in range(threads)]
  best_mjx = best_native = math.inf
  with mj_rollout.Rollout(nthread=threads) as r:
    r.rollout([m] * n_envs, datas, init, controls)
    for _ in range(repeats):  # interleaved, so that a slow spell of the machine hits both sides
      t = time.perf_counter()
      jax.block_until_ready(physics(dx))
      best_mjx = min(best_mjx, time.perf_counter() - t)
      t = time.perf_counter()
      r.rollout([m] * n_envs, datas, init, controls)
      best_native = min(best_native, time.perf_counter() - t)
  return n_envs * n_steps / best_mjx, n_envs * n_steps * 10 / best_native


def _native_loop_rate(env, n_steps, repeats=3):
  """Control steps/s of the plain Python loop a user would write without this project (best of
  `repeats` runs of n_steps, as the jitted figures are best-of too)."""
  import mujoco

  m = env.scene.full
  d = mujoco.MjData(m)
  p, h = env.track.start_pose
  d.qpos[:3] = p[0], p[1], h
  mujoco.mj_forward(m, d)
  tire_forces = tires.make_tire_forces(env.scene.physics, xp=np)
  renderer = mujoco.Renderer(m, spec.IMAGE_SIZE, spec.IMAGE_SIZE)
  site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "lidar")
  angles = np.radians(np.linspace(-90, 90, spec.LASER_BEAMS))
  group = np.array([0, 1, 0, 0, 0, 0], np.uint8)
  gid = np.zeros(1, np.int32)
  rng = np.random.default_rng(0)

  def timed_run():
    t = time.perf_counter()
    for _ in range(n_steps):
      a = rng.uniform(-1, 1, 2)
      d.ctrl[:] = [a[0] * 0.45, a[0] * 0.45, max(a[1], 0), max(a[1], 0)] + [max(-a[1], 0)] * 4
      for _ in range(env.config.substeps):
        d.qfrc_applied[:] = tire_forces(d.qpos, d.qvel)
        mujoco.mj_step(m, d)
      rot = d.site_xmat[site].reshape(3, 3)
      for ang in angles:
        mujoco.mj_ray(m, d, d.site_xpos[site], rot @ [math.cos(ang), math.sin(ang), 0], group, 1, -1, gid)
      renderer.update_scene(d, camera="front")
      renderer.render()
    return n_steps / (time.perf_counter() - t)

  best = max(timed_run() for _ in range(repeats))
  renderer.close()
  return best


def _compile_time(track):
  import jax
  from mjx_racer.sim.env import make_env

  jax.config.update("jax_enable_compilation_cache", False)
  env = make_env(track)
  t = time.perf_counter()
  key = jax.random.PRNGKey(0)
  reset = jax.jit(env.reset).lower(key).compile()
  state = reset(key)
  jax.jit(env.step).lower(state, np.zeros(spec.ACTION_SIZE, np.float32)).compile()
  return time.perf_counter() - t


def markdown_table(rows, results) -> str:
  head = (
    f"{results['num_envs']} envs, track `{results['track']}`, {results['n_devices']} device(s) "
    f"({results['device']})\n\n| figure | measured | goal met | notes |\n|---|---|---|---|\n"
  )
  return head + "".join(f"| {k} | {v} | {ok or '-'} | {note} |\n" for k, v, ok, note in rows)


def _sweep_sizes(text: str) -> list:
  try:
    sizes = [int(x) for x in text.split(",") if x.strip()]
  except ValueError:
    raise ValueError(f"--sweep takes comma-separated batch sizes, got {text!r}") from None
  if any(n < 1 for n in sizes):
    raise ValueError(f"--sweep batch sizes must be >= 1, got {text!r}")
  return sizes


EVAL_NOISE = {"physical": 0.1, "laser": 1.0, "camera": 20.0}
"""The timed sweeps' noisy level (the full experiment profile's), for the run's sensors."""


def eval_sweep_rows(run: str, track: str, steps: int, episodes: int = 8) -> list:
  """(key, value, goal, fmt, note) rows: env steps/s of the evaluation sweep of `run`'s seeds on
  `track`, every sensor subset x clean and EVAL_NOISE x `episodes`, as one program and split
  into sweep.row_groups' programs (each timed after its compile, the same work)."""
  from mjx_racer.evaluation import sweep as ev
  from mjx_racer.evaluation.policy import load_policy
  from mjx_racer.training import run_folder

  config = run_folder.read_run(run)[0]
  policies = [load_policy(run, seed) for seed in range(config.seeds)]
  rates, noisy = {}, {s: EVAL_NOISE[s] for s in config.sensors}
  for split in (False, True):
    kwargs = dict(tracks=[track], episodes=episodes, noise=(0.0, noisy), max_steps=steps, split=split)
    ev.evaluate(policies, log=lambda msg: None, show_steps=False, **kwargs)  # compiles
    timing = ev.evaluate(policies, log=lambda msg: None, show_steps=False, **kwargs)["timing"]
    rates[split] = next(iter(timing.values()))["env_steps_per_s"]
  what = f"{config.seeds} seeds x {2 ** len(config.sensors) - 1} subsets x 2 noise x {episodes} episodes"
  return [
    ("eval_sweep_whole_env_steps_per_s", rates[False], None, "{:,.0f}", f"{what}, one program"),
    ("eval_sweep_split_env_steps_per_s", rates[True], None, "{:,.0f}", f"{what}, row_groups' programs"),
    ("eval_sweep_split_speedup", rates[True] / rates[False], None, "{:.2f}x", "split / whole"),
  ]


def run_bench(args) -> int:
  import jax

  if args.num_envs < 1 or args.steps < 1 or args.repeats < 1:
    raise ValueError("--num-envs, --steps and --repeats must be >= 1")
  skip = set(x for x in args.skip.split(",") if x)
  unknown = skip - {"native", "rollout", "learn"}
  if unknown:
    raise ValueError(f"--skip {sorted(unknown)[0]!r} is not a part; allowed: native, rollout, learn")
  _sweep_sizes(args.sweep)
  all_sensors = spec.SENSORS
  results, rows = (
    {
      "device": str(jax.devices()[0].device_kind),
      "n_devices": jax.local_device_count(),
      "num_envs": args.num_envs,
      "track": args.track,
    },
    [],
  )

  def report(key, value, goal, fmt, note=""):
    results[key] = value
    ok = "" if goal is None else ("yes" if goal(value) else "NO")
    rows.append((key, fmt.format(value), ok, note))
    print(f"  {key:34s} {fmt.format(value):>12s}  {ok:4s} {note}", flush=True)

  print(
    f"mjx-racer bench: {args.num_envs} envs on {args.track}, {jax.local_device_count()} device(s) "
    f"[{jax.devices()[0].platform}]",
    flush=True,
  )
  report("compile_reset_step_s", _compile_time(args.track), lambda v: v <= 30, "{:.1f}", "goal <= 30 s")
  jax.config.update("jax_enable_compilation_cache", True)
  n, steps, rep = args.num_envs, args.steps, args.repeats
  rate1, env = env_rate(args.track, all_sensors, n, steps, rep)
  report("env_steps_per_s_1dev", rate1, None, "{:,.0f}", "all sensors, one device")
  best, mesh = rate1, None
  if jax.local_device_count() > 1 and n % jax.local_device_count() == 0:
    mesh = jax.make_mesh((jax.local_device_count(),), ("env",), axis_types=(jax.sharding.AxisType.Auto,))
    rate_n, _ = env_rate(args.track, all_sensors, n, steps, rep, mesh=mesh)
    report("env_steps_per_s_all_dev", rate_n, None, "{:,.0f}", f"sharded over {mesh.size} devices")
    best = max(best, rate_n)
  report("env_steps_per_s", best, lambda v: v >= 10_000, "{:,.0f}", "best of the above; goal >= 10,000")
  for size in _sweep_sizes(args.sweep):
    on_gpu = jax.devices()[0].platform == "gpu"
    rate, _ = env_rate(args.track, all_sensors, size, steps, rep)
    report(
      f"env_steps_per_s_{size}_envs",
      rate,
      (lambda v: v >= 1_000_000) if on_gpu else None,
      "{:,.0f}",
      "all sensors, one device" + ("; GPU goal >= 1,000,000" if on_gpu else ""),
    )
  sensor = _sensor_rates(env, n, steps, rep)
  report("camera_frames_per_s", sensor["camera"], lambda v: v >= 20_000, "{:,.0f}", "one device; goal >= 20,000")
  report("lidar_scans_per_s", sensor["laser"], None, "{:,.0f}", "one device")
  report(
    "lidar_share_of_step",
    rate1 / sensor["laser"],
    lambda v: v < 0.2,
    "{:.1%}",
    "scan time / step time, one device; goal < 20%",
  )
  if "native" not in skip:
    native = _native_loop_rate(env, args.native_steps)
    report("native_python_loop_steps_per_s", native, None, "{:,.1f}", "mj_step + 19 mj_ray + Renderer")
    report("speedup_vs_native_loop", best / native, lambda v: v >= 100, "{:,.0f}x", "goal >= 100x")
  if "rollout" not in skip:
    mjx_rate, native_rate = _physics_rates(env, n, 4 * steps, rep, mesh=mesh)
    where = f"sharded over {mesh.size} devices" if mesh is not None else "one device"
    report("physics_mjx_steps_per_s", mjx_rate, None, "{:,.0f}", f"{where}, tire forces, no sensors")
    report("physics_rollout_steps_per_s", native_rate, None, "{:,.0f}", "mujoco.rollout, 2 threads, no tire forces")
    report("physics_ratio_vs_rollout", mjx_rate / native_rate, lambda v: v >= 0.5, "{:.2f}x", "goal >= 0.5x")
  if "learn" not in skip:
    try:
      from mjx_racer.bench.learn import learn_rows
    except ImportError:
      learn_rows = None
    if learn_rows is not None:
      for key, value, goal, fmt, note in learn_rows(args):
        report(key, value, goal, fmt, note)
  if args.eval_run:
    for key, value, goal, fmt, note in eval_sweep_rows(args.eval_run, args.track, args.eval_steps):
      report(key, value, goal, fmt, note)
  if args.json:
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"results": results, "rows": rows}, indent=2))
    md = Path(args.json).with_suffix(".md")
    md.write_text(markdown_table(rows, results))
    print(f"wrote {args.json} and {md}")
  return 0
