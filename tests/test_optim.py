"""Tests for mjx_racer.learn.optim: Adam vs optax.adam, clipping vs optax, Polyak exactness."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjx_racer.learn import optim


def _loss(params, x, y):
  pred = jnp.tanh(x @ params["w"] + params["b"]) @ params["v"]
  return jnp.mean((pred - y) ** 2)


@pytest.mark.parametrize("lr,b1,b2", [(1e-3, 0.9, 0.999), (3e-2, 0.5, 0.9)])
def test_adam_matches_optax_over_100_steps(lr, b1, b2):
  kx, kw, kv = jax.random.split(jax.random.key(0), 3)
  x = jax.random.normal(kx, (16, 3))
  y = jnp.sin(x[:, :1])
  params = {"w": jax.random.normal(kw, (3, 8)), "b": jnp.zeros(8), "v": jax.random.normal(kv, (8, 1))}
  ours, ref = optim.adam(lr, b1, b2), optax.adam(lr, b1, b2)

  @jax.jit
  def run(params):
    def body(carry, _):
      p, s, q, r = carry
      u, s = ours.update(jax.grad(_loss)(p, x, y), s)
      v, r = ref.update(jax.grad(_loss)(q, x, y), r, q)
      return (optim.apply_updates(p, u), s, optax.apply_updates(q, v), r), None

    carry, _ = jax.lax.scan(body, (params, ours.init(params), params, ref.init(params)), None, 100)
    return carry[0], carry[2], carry[1].count

  got, want, count = run(params)
  assert int(count) == 100
  for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
    np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
  moved = max(
    float(jnp.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(params))
  )
  assert moved > 100 * lr * 0.05  # the comparison is not between two unmoved copies


def test_first_step_is_sign_times_lr():
  opt = optim.adam(0.1)
  g = {"a": jnp.array([2.0, -3.0, 0.5])}
  u, _ = opt.update(g, opt.init(g))
  np.testing.assert_allclose(u["a"], -0.1 * jnp.sign(g["a"]), rtol=1e-5)


def test_polyak_exact():
  target = {"a": jnp.array([1.0, 2.0]), "b": {"c": jnp.array(-4.0)}}
  online = {"a": jnp.array([3.0, -2.0]), "b": {"c": jnp.array(4.0)}}
  out = optim.polyak(target, online, 0.25)
  np.testing.assert_array_equal(out["a"], [1.5, 1.0])
  np.testing.assert_array_equal(out["b"]["c"], -2.0)
  same = optim.polyak(target, online, 1.0)
  np.testing.assert_array_equal(same["a"], online["a"])
  np.testing.assert_array_equal(optim.polyak(target, online, 0.0)["a"], target["a"])


def test_adam_validation():
  with pytest.raises(ValueError, match="learning_rate"):
    optim.adam(0.0)
  with pytest.raises(ValueError, match="b1"):
    optim.adam(1e-3, b1=1.0)


@pytest.mark.parametrize("max_norm", [0.5, 3.0, 100.0])
def test_clip_by_global_norm_matches_optax(max_norm):
  g = {"a": jnp.array([2.0, -3.0, 0.5]), "b": {"c": jnp.arange(4.0).reshape(2, 2)}}  # norm about 5.2
  want, _ = optax.clip_by_global_norm(max_norm).update(g, optax.EmptyState())
  got = optim.clip_by_global_norm(g, max_norm)
  for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
    np.testing.assert_allclose(a, b, rtol=1e-6)
  norm = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(got))))
  assert norm == pytest.approx(min(max_norm, float(optax.global_norm(g))), rel=1e-6)
  assert optim.clip_by_global_norm(g, 0.0) is g  # 0 = off


def test_lazy_adam_keeps_zero_gradient_entries_and_steps_the_others_as_adam():
  """After a step with gradients everywhere, a step whose gradient is zero on some entries moves
  the others exactly as Adam does and leaves those entries, and their moments, as they were."""
  opt = optim.adam(1e-2)
  params = {"a": jnp.arange(4.0), "b": jnp.ones((2, 2))}
  state = opt.init(params)
  g1 = {"a": jnp.array([1.0, -2.0, 3.0, 0.5]), "b": jnp.full((2, 2), 0.3)}
  u1, state = opt.update(g1, state)
  params = optim.apply_updates(params, u1)
  g2 = {"a": jnp.array([0.7, 0.0, -1.0, 0.0]), "b": jnp.zeros((2, 2))}
  plain_u, plain = opt.update(g2, state)
  lazy_u, lazy = optim.lazy_where_zero(g2, plain_u, plain, state)
  assert np.all(np.asarray(plain_u["b"]) != 0)  # Adam alone steps b on its momentum
  zero = np.asarray(g2["a"]) == 0
  np.testing.assert_array_equal(np.asarray(lazy_u["a"])[zero], 0.0)
  np.testing.assert_array_equal(np.asarray(lazy_u["a"])[~zero], np.asarray(plain_u["a"])[~zero])
  np.testing.assert_array_equal(np.asarray(lazy_u["b"]), 0.0)
  for field in ("mu", "nu"):
    new, old, ref = getattr(lazy, field), getattr(state, field), getattr(plain, field)
    np.testing.assert_array_equal(np.asarray(new["b"]), np.asarray(old["b"]))
    np.testing.assert_array_equal(np.asarray(new["a"])[zero], np.asarray(old["a"])[zero])
    np.testing.assert_array_equal(np.asarray(new["a"])[~zero], np.asarray(ref["a"])[~zero])
  assert int(lazy.count) == int(plain.count) == 2


def test_polyak_with_before_moves_only_the_targets_of_changed_entries():
  before = {"w": jnp.array([1.0, 2.0, 3.0])}
  online = {"w": jnp.array([1.5, 2.0, 4.0])}
  target = {"w": jnp.array([0.0, 0.0, 0.0])}
  out = optim.polyak(target, online, 0.25, before)
  np.testing.assert_allclose(np.asarray(out["w"]), [0.375, 0.0, 1.0])
