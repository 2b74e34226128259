"""Tests for mjx_racer.learn.replay: wrap-around, stack rebuild, weights, dtypes, size."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.training import config as config_lib, presets
from mjx_racer.learn import replay

CAPACITY, NUM_ENVS, STACK = 11, 3, 4


def _frame(uid):
  """Known frame contents for a unique frame id."""
  return dict(
    physical=np.array([uid, -uid, 0.5], np.float32),
    laser=np.full((5,), uid, np.float32),
    camera=np.full((2, 2, 3), uid % 251, np.uint8),
  )


def _stacked(frames):
  """Env-style obs from a list of frames, newest first."""
  return dict(
    physical=frames[0]["physical"],
    laser=np.stack([f["laser"] for f in frames]),
    camera=np.stack([f["camera"] for f in frames]),
  )


def _simulate(num_steps, seed, moving=False):
  """Runs a fake env with random resets; returns per-step records and StepData list.
  moving: each reset's stack holds STACK distinct frames (a start history), else copies."""
  rng = np.random.default_rng(seed)
  uid = iter(range(1, 10**6))

  def start():
    first = _frame(next(uid))
    return [first] + [_frame(next(uid)) if moving else first for _ in range(STACK - 1)]

  stacks = [start() for _ in range(NUM_ENVS)]
  first = [True] * NUM_ENVS
  records, steps = {}, []
  for t in range(num_steps):
    obs = [_stacked(s) for s in stacks]
    done = rng.random(NUM_ENVS) < 0.12
    trunc = ~done & (rng.random(NUM_ENVS) < 0.08)
    action = rng.uniform(-1, 1, (NUM_ENVS, 2)).astype(np.float32)
    reward = rng.normal(size=NUM_ENVS).astype(np.float32)
    for e in range(NUM_ENVS):
      records[int(obs[e]["physical"][0])] = dict(
        obs=obs[e], done=done[e], trunc=trunc[e], action=action[e], reward=reward[e], t=t, e=e
      )
    steps.append(
      replay.StepData(
        obs={k: np.stack([o[k] for o in obs]) for k in obs[0]},
        action=action,
        reward=reward,
        done=done,
        truncation=trunc,
        is_first=np.array(first),
      )
    )
    for e in range(NUM_ENVS):
      if done[e] or trunc[e]:
        stacks[e], first[e] = start(), True
      else:
        stacks[e], first[e] = [_frame(next(uid))] + stacks[e][: STACK - 1], False
      records.setdefault(("next", t, e), _stacked(stacks[e]))
  return records, steps


def _fill(steps, history_slots=0):
  buf = replay.init(CAPACITY, NUM_ENVS, {k: v[0] for k, v in steps[0].obs.items()}, history_slots=history_slots)
  insert = jax.jit(replay.insert)
  for s in steps:
    buf = insert(buf, s)
  return buf


def test_wrap_around_matches_python_list():
  records, steps = _simulate(27, seed=0)
  buf = replay.init(CAPACITY, NUM_ENVS, {k: v[0] for k, v in steps[0].obs.items()})
  model, insert = [], jax.jit(replay.insert)
  for s in steps:
    buf = insert(buf, s)
    model.append(s)
    host = jax.tree_util.tree_map(np.asarray, buf)
    for age, old in enumerate(reversed(model[-CAPACITY:])):
      slot = (int(buf.insert_pos) - 1 - age) % CAPACITY
      np.testing.assert_array_equal(host.frames["camera"][slot], old.obs["camera"][:, 0])
      np.testing.assert_array_equal(host.reward[slot], old.reward)
      np.testing.assert_array_equal(host.is_first[slot], old.is_first)
  assert int(buf.count) == 27 and int(buf.insert_pos) == 27 % CAPACITY


def _check_against_records(batch, records) -> list:
  """Asserts every sampled transition is the simulated one; returns the (t, env) of each sample."""
  batch = jax.tree_util.tree_map(np.asarray, batch)
  seen = []
  for i in range(batch.reward.shape[0]):
    uid = int(batch.obs["physical"][i, 0])
    rec = records[uid]
    seen.append((rec["t"], rec["e"]))
    for k in ("physical", "laser", "camera"):
      np.testing.assert_array_equal(batch.obs[k][i], rec["obs"][k])
    np.testing.assert_array_equal(batch.action[i], rec["action"])
    assert batch.discount[i] == pytest.approx(0.0 if rec["done"] else 0.99)
    assert batch.weight[i] == (0.0 if rec["trunc"] else 1.0)
    if not (rec["done"] or rec["trunc"]):
      nxt = records[("next", rec["t"], rec["e"])]
      for k in ("physical", "laser", "camera"):
        np.testing.assert_array_equal(batch.next_obs[k][i], nxt[k])
  return seen


def _valid_range(num_steps) -> set:
  """(t, env) of every sampleable step: no newest step, no step missing stack predecessors."""
  newest = num_steps - 1
  oldest = 0 if num_steps <= CAPACITY else num_steps - CAPACITY + STACK - 1
  return {(t, e) for t in range(oldest, newest) for e in range(NUM_ENVS)}


@pytest.mark.parametrize("num_steps", [7, 40])
def test_rebuilt_stacks_equal_env_stacks(num_steps):
  records, steps = _simulate(num_steps, seed=num_steps)
  batch = jax.jit(replay.sample, static_argnums=2)(_fill(steps), jax.random.key(1), 1500)
  assert set(_check_against_records(batch, records)) == _valid_range(num_steps)


@pytest.mark.parametrize("num_steps", [7, 40])
def test_rebuilt_stacks_carry_each_resets_start_history(num_steps):
  records, steps = _simulate(num_steps, seed=num_steps, moving=True)
  batch = jax.jit(replay.sample, static_argnums=2)(_fill(steps, history_slots=CAPACITY), jax.random.key(1), 1500)
  assert set(_check_against_records(batch, records)) == _valid_range(num_steps)


def test_overwritten_start_histories_fall_back_to_the_first_frame():
  records, steps = _simulate(40, seed=5, moving=True)
  buf = _fill(steps, history_slots=1)  # only each env's newest episode keeps its start history
  batch = jax.tree_util.tree_map(np.asarray, jax.jit(replay.sample, static_argnums=2)(buf, jax.random.key(1), 1500))
  episode = np.asarray(buf.episode)
  stored_episodes = episode[(int(buf.insert_pos) - 1) % CAPACITY] - episode.min(axis=0) + 1  # per env
  kinds = set()
  for i in range(1500):
    rec = records[int(batch.obs["physical"][i, 0])]
    env_stack, got = rec["obs"]["laser"], batch.obs["laser"][i]
    if np.array_equal(got, env_stack):
      kinds.add("as emitted")
    else:  # rows past the episode's first step repeat it; rows before it are as the env emitted them
      same = [np.array_equal(g, e) for g, e in zip(got, env_stack)]
      j = same.index(False)
      np.testing.assert_array_equal(got[j:], np.repeat(got[j - 1 : j], STACK - j, 0))
      kinds.add("repeat")
  assert kinds == {"as emitted", "repeat"}
  assert stored_episodes.min() > 1  # several episodes per env, so older ones lost their histories


def test_training_keeps_start_histories_only_for_moving_starts_with_stacked_sensors():
  moving = presets.resolve("cpu-default", start_history=True)
  assert config_lib.history_slots(moving) == 65_536 // 16 // config_lib.HISTORY_EVERY
  for config in (
    presets.resolve("cpu-default"),
    presets.resolve("cpu-default", start_history=True, sensors="physical"),
    presets.resolve("cpu-default", start_history=True, start_speed_max=0.0),
  ):
    assert config_lib.history_slots(config) == 0


def test_history_slots_cost_memory_only_when_asked():
  example = {"laser": np.zeros((STACK, 5), np.float32), "camera": np.zeros((STACK, 2, 2, 3), np.uint8)}
  plain, kept = replay.init(CAPACITY, NUM_ENVS, example), replay.init(CAPACITY, NUM_ENVS, example, history_slots=4)
  assert plain.history == {} and kept.history["camera"].shape == (4, NUM_ENVS, STACK - 1, 2, 2, 3)
  extra = -(-4 * (STACK - 1) * (5 * 4 + 12) // CAPACITY)
  assert replay.bytes_per_transition(kept) == replay.bytes_per_transition(plain) + extra
  with pytest.raises(ValueError, match="history_slots"):
    replay.init(CAPACITY, NUM_ENVS, example, history_slots=-1)


@pytest.mark.parametrize("num_steps", [7, 40])
def test_stratified_sample_draws_valid_transitions_a_fixed_number_per_env(num_steps):
  records, steps = _simulate(num_steps, seed=num_steps)
  batch = jax.jit(replay.stratified_sample, static_argnums=2)(_fill(steps), jax.random.key(1), 1500)
  seen = _check_against_records(batch, records)
  assert set(seen) == _valid_range(num_steps)
  assert [e for _, e in seen] == [e for e in range(NUM_ENVS) for _ in range(1500 // NUM_ENVS)]  # strata in order


@pytest.mark.parametrize("n_step", [1, 3])
def test_n_step_returns_match_a_python_walk(n_step):
  """m-step reward sums and bootstraps, cut at episode ends, truncations and the newest step."""
  num_steps, gamma = 40, 0.9
  records, steps = _simulate(num_steps, seed=3)
  at = {(r["t"], r["e"]): r for k, r in records.items() if not isinstance(k, tuple)}
  batch = jax.tree_util.tree_map(
    np.asarray, jax.jit(replay.sample, static_argnums=(2, 3, 4))(_fill(steps), jax.random.key(2), 600, gamma, n_step)
  )
  horizons = set()
  for i in range(600):
    rec = records[int(batch.obs["physical"][i, 0])]
    t, e = rec["t"], rec["e"]
    ret, scale, m, terminal = 0.0, 1.0, 0, False
    while m < n_step and t + m < num_steps - 1 and (m == 0 or not at[(t + m, e)]["trunc"]):
      ret += scale * at[(t + m, e)]["reward"]
      scale, m = scale * gamma, m + 1
      if at[(t + m - 1, e)]["done"]:
        terminal = True
        break
    horizons.add(m)
    assert batch.reward[i] == pytest.approx(ret, rel=1e-5, abs=1e-6)
    assert batch.discount[i] == pytest.approx(0.0 if terminal else scale, rel=1e-6)
    if not terminal and not rec["trunc"]:
      nxt = at[(t + m, e)]["obs"] if m > 1 else records[("next", t, e)]
      for k in ("physical", "laser", "camera"):
        np.testing.assert_array_equal(batch.next_obs[k][i], nxt[k])
  assert horizons == set(range(1, n_step + 1))


def _random_buffer(num_envs, steps=30, capacity=16):
  rng = np.random.default_rng(num_envs)
  example = dict(physical=np.zeros(3, np.float32), laser=np.zeros((STACK, 5), np.float32))
  buf, insert = replay.init(capacity, num_envs, example), jax.jit(replay.insert)
  for _ in range(steps):
    buf = insert(
      buf,
      replay.StepData(
        obs=dict(
          physical=rng.normal(size=(num_envs, 3)).astype(np.float32),
          laser=rng.normal(size=(num_envs, STACK, 5)).astype(np.float32),
        ),
        action=rng.uniform(-1, 1, (num_envs, 2)),
        reward=rng.normal(size=num_envs),
        done=rng.random(num_envs) < 0.1,
        truncation=rng.random(num_envs) < 0.1,
        is_first=rng.random(num_envs) < 0.2,
      ),
    )
  return buf


@pytest.mark.parametrize("num_envs, batch_size, shard_counts", [(8, 4, (2, 4)), (6, 12, (2, 3, 6)), (4, 16, (2, 4))])
def test_stratified_sample_of_env_shards_is_a_slice_of_the_whole_minibatch(num_envs, batch_size, shard_counts):
  """A device holding envs [d E/D, (d+1) E/D) draws minibatch samples [d B/D, (d+1) B/D) exactly."""
  buf, key = _random_buffer(num_envs), jax.random.key(7)
  sample = jax.jit(replay.stratified_sample, static_argnames=("batch_size", "num_shards"))
  whole = sample(buf, key, batch_size=batch_size)
  assert float(whole.weight.sum()) > 0
  for shards in shard_counts:
    per = num_envs // shards
    parts = [
      sample(
        dataclasses.replace(
          buf,
          **{
            f: jax.tree_util.tree_map(lambda x: x[:, d * per : (d + 1) * per], getattr(buf, f))
            for f in ("frames", "action", "reward", "done", "truncation", "is_first")
          },
        ),
        key,
        batch_size=batch_size,
        shard=d,
        num_shards=shards,
      )
      for d in range(shards)
    ]
    joined = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    jax.tree_util.tree_map(np.testing.assert_array_equal, joined, whole)
  with pytest.raises(ValueError, match="must divide both batch_size"):
    replay.stratified_sample(buf, key, batch_size + 1, num_shards=2)


def test_cannot_sample_empty_gives_zero_weight():
  _, steps = _simulate(1, seed=3)
  buf = _fill(steps)
  assert int(replay.num_sampleable(buf)) == 0
  assert float(replay.sample(buf, jax.random.key(0), 8).weight.sum()) == 0.0


def test_dtypes_kept_and_size_budget():
  example = dict(
    physical=np.zeros(10, np.float32), laser=np.zeros((4, 19), np.float32), camera=np.zeros((4, 64, 64, 3), np.uint8)
  )
  buf = replay.init(8, 2, example)
  assert buf.frames["camera"].dtype == jnp.uint8
  assert buf.frames["camera"].shape == (8, 2, 64, 64, 3)
  assert buf.frames["laser"].shape == (8, 2, 19)
  assert buf.done.dtype == jnp.bool_
  assert replay.bytes_per_transition(buf) <= 13000
  assert replay.bytes_per_transition(buf) == 64 * 64 * 3 + 19 * 4 + 10 * 4 + 2 * 4 + 4 + 3 + 4  # + episode index
  step = replay.StepData(
    obs={k: np.stack([v, v]) for k, v in example.items()},
    action=np.zeros((2, 2)),
    reward=np.zeros(2),
    done=np.zeros(2),
    truncation=np.zeros(2),
    is_first=np.ones(2),
  )
  buf = replay.insert(buf, step)
  sampled = replay.sample(buf, jax.random.key(0), 3)
  assert sampled.obs["camera"].dtype == jnp.uint8 and sampled.obs["camera"].shape == (3, 4, 64, 64, 3)
  bad = dataclasses.replace(step, obs=dict(step.obs, camera=step.obs["camera"].astype(np.float32)))
  with pytest.raises(ValueError, match="camera"):
    replay.insert(buf, bad)
