"""Tests for mjx_racer.learn.networks: shapes, conv vs NumPy, batch norm, masks, dropout."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.learn import networks, sensor_dropout
from mjx_racer.sim import spec


def _obs(seed, batch, sensors=spec.SENSORS):
  """Raw observations in the env's ranges (NumPy RNG: no per-shape compiles)."""
  rng = np.random.default_rng(seed)
  full = dict(
    physical=rng.uniform(-50, 200, (batch, 10)).astype(np.float32),
    laser=rng.uniform(0, 100, (batch, 4, 19)).astype(np.float32),
    camera=rng.integers(0, 256, (batch, 4, 64, 64, 3)).astype(np.uint8),
  )
  return {s: full[s] for s in sensors}


def _jit(net):
  """The network with jitted closures (eager op-by-op dispatch compiles each op)."""
  return dataclasses.replace(
    net,
    init=jax.jit(net.init),
    apply=jax.jit(net.apply, static_argnums=4),
    extract=jax.jit(net.extract, static_argnums=3),
  )


SUBSETS = [s for r in (1, 2, 3) for s in itertools.combinations(spec.SENSORS, r)]


def test_feature_widths():
  net = _jit(networks.make_network(spec.SENSORS, head_size=2))
  assert net.feature_widths == (10, 52, 512)


@pytest.mark.parametrize("sensors", SUBSETS)
def test_shapes_for_every_subset(sensors):
  net = _jit(networks.make_network(sensors, head_size=3, extra_size=2, hidden=8))
  params, bn = net.init(jax.random.key(0))
  obs = _obs(1, 2, sensors)
  mask = jnp.ones((2, len(sensors)), bool)
  out, new_bn = net.apply(params, bn, obs, mask, True, extra=jnp.zeros((2, 2)))
  assert out.shape == (2, 3) and out.dtype == jnp.float32
  assert jax.tree_util.tree_structure(new_bn) == jax.tree_util.tree_structure(bn)
  features, _ = net.extract(params, bn, obs, False)
  assert net.fuse(features, mask).shape == (2, sum(net.feature_widths))


def test_canonical_order_enforced():
  with pytest.raises(ValueError, match="canonical"):
    networks.make_network(("camera", "laser"), 2)
  with pytest.raises(ValueError, match="subset"):
    networks.make_network(("lidar",), 2)


def _np_conv(x, w, stride):
  """Channels-last VALID convolution by explicit loops (1-D or 2-D)."""
  k = w.shape[0]
  if x.ndim == 3:
    n_out = (x.shape[1] - k) // stride + 1
    return np.stack([np.einsum("bkc,kco->bo", x[:, i * stride : i * stride + k], w) for i in range(n_out)], axis=1)
  n_out = (x.shape[1] - k) // stride + 1
  out = np.zeros((x.shape[0], n_out, n_out, w.shape[-1]))
  for i in range(n_out):
    for j in range(n_out):
      patch = x[:, i * stride : i * stride + k, j * stride : j * stride + k]
      out[:, i, j] = np.einsum("bhwc,hwco->bo", patch, w)
  return out


@pytest.mark.parametrize(
  "shape, kernel, stride",
  [
    ((3, 19, 4), 4, 1),  # the laser's banded matrix
    ((2, 21, 3), 3, 2),  # 1-D, another stride, a remainder
    ((2, 16, 16, 12), 4, 4),  # the camera's patches
    ((2, 10, 11, 5), 3, 3),  # patches with a remainder cropped
    ((2, 9, 9, 3), 3, 2),  # 2-D overlapping: lax fallback
  ],
)
def test_conv_rewrites_equal_lax_conv_with_gradients(shape, kernel, stride):
  kx, kw, kg = jax.random.split(jax.random.key(5), 3)
  x = jax.random.normal(kx, shape)
  w = jax.random.normal(kw, (kernel,) * (len(shape) - 2) + (shape[-1], 6))
  spatial = "HW"[: len(shape) - 2] if len(shape) == 4 else "W"
  dims = ("N" + spatial + "C", spatial + "IO", "N" + spatial + "C")

  def ref(x, w):
    return jax.lax.conv_general_dilated(
      x, w, (stride,) * (len(shape) - 2), "VALID", dimension_numbers=dims, precision=jax.lax.Precision.HIGHEST
    )

  got, want = networks.conv(x, w, stride), ref(x, w)
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  probe = jax.random.normal(kg, want.shape)
  grads = [
    jax.grad(lambda x, w: jnp.sum(f(x, w) * probe), argnums=(0, 1))(x, w)
    for f in (lambda x, w: networks.conv(x, w, stride), ref)
  ]
  for g, r in zip(*grads):
    np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("sensor", ["laser", "camera"])
def test_extractor_matches_numpy_in_eval_mode(sensor):
  net = _jit(networks.make_network((sensor,), head_size=1, hidden=4))
  params, bn = net.init(jax.random.key(2))
  # Non-trivial running stats and BN affine parameters.
  bn = jax.tree_util.tree_map(lambda v: v * 1.5 + 0.1, bn)
  params = dict(params)
  params[sensor] = jax.tree_util.tree_map(lambda v: v * 0.7 + 0.05, params[sensor])
  obs = _obs(3, 2, (sensor,))
  features, _ = net.extract(params, bn, obs, False)
  raw = np.asarray(obs[sensor], np.float64)
  if sensor == "laser":
    x, convs = np.swapaxes(raw / 100.0, 1, 2), networks.LASER_CONVS
  else:
    x = np.concatenate([raw[:, k] for k in range(4)], axis=-1) / 255.0  # frame-major channels
    convs = networks.CAMERA_CONVS
  for i, (_, stride, _) in enumerate(convs):
    x = _np_conv(x, np.asarray(params[sensor][f"conv{i}"]["w"]), stride)
    x = np.maximum(x, 0)
    st, p = bn[sensor][f"bn{i}"], params[sensor][f"bn{i}"]
    x = (x - st["mean"]) / np.sqrt(st["var"] + networks.BN_EPS) * p["scale"] + p["bias"]
  np.testing.assert_allclose(features[sensor], x.reshape(2, -1), rtol=2e-4, atol=2e-5)


def test_batch_norm_train_and_eval():
  x = jax.random.normal(jax.random.key(4), (8, 5, 3)) * 3.0 + 2.0
  params = {"scale": jnp.ones(3), "bias": jnp.zeros(3)}
  state = {"mean": jnp.full(3, 0.5), "var": jnp.full(3, 2.0)}
  y, new = networks.batch_norm(params, state, x, True, 0.9)
  np.testing.assert_allclose(y.mean(axis=(0, 1)), 0, atol=1e-5)
  np.testing.assert_allclose(y.var(axis=(0, 1)), 1, rtol=1e-3)
  np.testing.assert_allclose(new["mean"], 0.9 * 0.5 + 0.1 * x.mean(axis=(0, 1)), rtol=1e-6)
  np.testing.assert_allclose(new["var"], 0.9 * 2.0 + 0.1 * x.var(axis=(0, 1)), rtol=1e-6)
  y_eval, same = networks.batch_norm(params, state, x, False, 0.9)
  np.testing.assert_allclose(y_eval, (x - 0.5) / np.sqrt(2.0 + networks.BN_EPS), rtol=1e-5)
  assert same is state


def test_physical_is_scaled_identity_and_mask_rescales():
  net = _jit(networks.make_network(spec.SENSORS, head_size=2, hidden=4))
  params, bn = net.init(jax.random.key(5))
  obs = _obs(6, 3)
  features, _ = net.extract(params, bn, obs, False)
  np.testing.assert_allclose(features["physical"], obs["physical"] / networks.PHYSICAL_SCALE, rtol=1e-6)
  table = sensor_dropout.dropping_configs(3)
  for row in table:
    mask = jnp.broadcast_to(row, (3, 3))
    fused = net.fuse(features, mask)
    a = sum(net.feature_widths) / sum(k for k, on in zip(net.feature_widths, row) if on)
    blocks = np.split(np.asarray(fused), np.cumsum(net.feature_widths)[:-1], axis=1)
    for on, s, block in zip(row, net.sensors, blocks):
      np.testing.assert_allclose(block, features[s] * (a if on else 0.0), rtol=1e-6)


def test_dropped_sensor_does_not_affect_output():
  net = _jit(networks.make_network(spec.SENSORS, head_size=2, hidden=8))
  params, bn = net.init(jax.random.key(7))
  obs = _obs(8, 4)
  other = dict(obs, camera=_obs(9, 4)["camera"])
  off = jnp.array([[True, True, False]] * 4)
  out_a, _ = net.apply(params, bn, obs, off, False)
  out_b, _ = net.apply(params, bn, other, off, False)
  np.testing.assert_allclose(out_a, out_b, rtol=1e-6)
  on = jnp.ones((4, 3), bool)
  assert not np.allclose(net.apply(params, bn, obs, on, False)[0], net.apply(params, bn, other, on, False)[0])


def test_camera_channel_layout_is_frame_major():
  x = np.zeros((1, 4, 64, 64, 3), np.uint8)
  x[0, 2, :, :, 1] = 255  # frame 2, green
  y = np.asarray(networks.preprocess("camera", x))
  assert y.shape == (1, 64, 64, 12)
  np.testing.assert_array_equal(y[0, 0, 0], np.eye(12)[2 * 3 + 1])


def test_standard_dropout_is_inverted_and_keyed():
  net = _jit(networks.make_network(("physical",), head_size=1, hidden=4, dropout_rate=0.25))
  features = {"physical": jnp.ones((400, 10))}
  mask = jnp.ones((400, 1), bool)
  np.testing.assert_array_equal(net.fuse(features, mask), 1.0)
  dropped = np.asarray(net.fuse(features, mask, jax.random.key(0)))
  np.testing.assert_allclose(np.unique(dropped), [0.0, 1.0 / 0.75], rtol=1e-6)
  assert abs((dropped == 0).mean() - 0.25) < 0.03
  assert not np.array_equal(dropped, net.fuse(features, mask, jax.random.key(1)))


def test_trunk_exposes_last_hidden_and_fused_gradient():
  net = _jit(networks.make_network(("physical", "laser"), head_size=2, hidden=6))
  params, bn = net.init(jax.random.key(10))
  obs = _obs(11, 5, net.sensors)
  features, _ = net.extract(params, bn, obs, False)
  fused = net.fuse(features, jnp.ones((5, 2), bool))
  out, last = net.trunk(params, fused)
  assert last.shape == (5, 6) and (np.asarray(last) >= 0).all()
  np.testing.assert_allclose(out, net.apply(params, bn, obs, jnp.ones((5, 2)), False)[0], rtol=1e-6)
  g = jax.grad(lambda f: net.trunk(params, f)[0].sum())(fused)
  assert g.shape == fused.shape and np.abs(g).sum() > 0


def test_two_seeds_differ():
  net = _jit(networks.make_network(("laser",), head_size=1, hidden=4))
  a, _ = net.init(jax.random.key(0))
  b, _ = net.init(jax.random.key(1))
  assert not np.allclose(a["laser"]["conv0"]["w"], b["laser"]["conv0"]["w"])
  assert not np.allclose(a["fc0"]["w"], b["fc0"]["w"])


def _fused_norms(fusion, seed=11, batch=64):
  """Mean fused-input norm per dropping configuration, batch-norm in train mode, on one fixed batch."""
  net = _jit(networks.make_network(spec.SENSORS, head_size=2, hidden=4, fusion=fusion))
  params, bn = net.init(jax.random.key(seed))
  features, _ = net.extract(params, bn, _obs(seed, batch), True)
  table = sensor_dropout.dropping_configs(3)
  norms = [
    float(jnp.mean(jnp.linalg.norm(net.fuse(features, jnp.broadcast_to(row, (batch, 3))), axis=1))) for row in table
  ]
  return features, np.array(norms)


def test_balanced_fusion_normalises_every_block_to_unit_scale():
  features, _ = _fused_norms("balanced")
  for s in spec.SENSORS:
    rms = float(jnp.sqrt(jnp.mean(jnp.square(features[s]))))
    assert rms == pytest.approx(1.0, abs=0.02), s


def test_balanced_fusion_keeps_the_fused_norm_across_the_seven_configurations():
  _, balanced = _fused_norms("balanced")
  assert balanced.max() / balanced.min() < 1.2, balanced
  _, paper = _fused_norms("paper")
  assert paper.max() / paper.min() > 3.0, paper  # the paper's alpha on zero-mean blocks


def test_balanced_fusion_has_a_physical_batch_norm_and_rejects_unknown_fusions():
  net = _jit(networks.make_network(("physical",), head_size=1, hidden=4, fusion="balanced"))
  params, bn = net.init(jax.random.key(0))
  assert params["physical"]["bn0"]["scale"].shape == (10,) and bn["physical"]["bn0"]["var"].shape == (10,)
  obs = _obs(3, 8, ("physical",))
  _, new_bn = net.apply(params, bn, obs, jnp.ones((8, 1), bool), True)
  assert not np.allclose(new_bn["physical"]["bn0"]["mean"], 0.0)  # running statistics move in train mode
  with pytest.raises(ValueError, match="fusion"):
    networks.make_network(("physical",), head_size=1, fusion="concat")


def test_mask_input_tells_a_dropped_block_from_one_that_reads_zeros():
  """Without mask_input a sensor that is off and blocks that read their average (zeros) give the
  same output; with it the trunk reads the mask beside them, and a dropped sensor still does not
  affect the output."""
  features = {"physical": jnp.ones((2, 10)), "laser": jnp.zeros((2, 52))}
  off, on = jnp.array([[True, False]] * 2), jnp.ones((2, 2), bool)
  plain = networks.make_network(("physical", "laser"), head_size=2, hidden=4)
  net = networks.make_network(("physical", "laser"), head_size=2, hidden=4, mask_input=True)
  fused = net.fuse(features, off)
  assert fused.shape == (2, 62 + 2)
  np.testing.assert_array_equal(fused[:, -2:], np.array([[1.0, 0.0]] * 2))
  params, bn = net.init(jax.random.key(3))
  assert params["fc0"]["w"].shape == (64, 4)
  obs, other = _obs(1, 2, ("physical", "laser")), _obs(2, 2, ("physical", "laser"))
  other = dict(other, physical=obs["physical"])
  np.testing.assert_allclose(net.apply(params, bn, obs, off, False)[0], net.apply(params, bn, other, off, False)[0])
  zeros = {"physical": jnp.zeros((2, 10)), "laser": jnp.zeros((2, 52))}  # every block at its average
  plain_params, _ = plain.init(jax.random.key(3))
  plain_out = [plain.trunk(plain_params, plain.fuse(zeros, m))[0] for m in (off, on)]
  np.testing.assert_array_equal(plain_out[0], plain_out[1])  # without the mask: the same sub-policy
  out_off, out_on = (net.trunk(params, net.fuse(zeros, m))[0] for m in (off, on))
  assert not np.allclose(out_off, out_on)
