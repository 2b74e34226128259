"""Multimodal policy / value networks (paper section 3 and supplementary
"Network Architecture") as pure-JAX init/apply pairs.

Each sensor has its own feature-extraction path, fed RAW observations and scaled
by fixed constants inside the network:

  physical (B, 10)            / PHYSICAL_SCALE -> identity             K = 10
  laser    (B, 4, 19) meters  / 100 -> (B, 19, 4) beams x scans
           conv1d 4 filters size 4 -> relu -> BN   (B, 16, 4)
           conv1d 4 filters size 4 -> relu -> BN   (B, 13, 4)  flatten  K = 52
  camera   (B, 4, 64, 64, 3) uint8 / 255 -> (B, 64, 64, 12) frames x RGB
           conv2d 16 4x4 stride 4 -> relu -> BN    (B, 16, 16, 16)
           conv2d 32 2x2 stride 2 -> relu -> BN    (B, 8, 8, 32)
           conv2d 32 2x2 stride 2 -> relu -> BN    (B, 4, 4, 32)  flatten  K = 512

The flattened blocks are concatenated in canonical sensor order into the fused
state. Sensor Dropout multiplies block i by the fusion rule's multiplier
(sensor_dropout.block_scales): fusion="paper" is the paper's alpha_c * delta_c^(i) on
these blocks as they are; fusion="balanced" also batch-normalises the physical block
(so every block is unit-variance features), weights each block so that all add the
same squared norm, and keeps the fused norm the same in every configuration. The
"standard dropout" baseline applies inverted Dropout to the fused state instead.
With mask_input the mask itself (M values, 1 = on) is appended to the fused state.
Then fused -> fc 200 relu -> [., extra] -> fc 200 relu -> linear head, where extra
is the action of a critic: it joins at the second layer, as in DDPG (Lillicrap et
al. 2016), so that 512 camera features do not drown its two inputs. Convolutions have no bias (batch norm's shift replaces it).
Batch norm keeps running mean/var in a separate `bn_state` pytree: train mode
normalises with batch statistics and returns updated running statistics, eval mode
uses the running statistics and returns `bn_state` unchanged.
"""

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import sensor_dropout
from mjx_racer.sim import spec
from mjx_racer.types import Obs, Params, PRNGKey

PHYSICAL_SCALE = np.array([60.0, 60.0, 60.0, 1.0, np.pi, 200.0, 200.0, 200.0, 200.0, 200.0], np.float32)
"""Divisors for [vx, vy, vz, trackPos, heading, 4 wheel spins, motor speed]."""
LASER_SCALE = 100.0
CAMERA_SCALE = 255.0
BN_EPS = 1e-5

# (kernel, stride, filters) per convolution layer.
LASER_CONVS = ((4, 1, 4), (4, 1, 4))
CAMERA_CONVS = ((4, 4, 16), (2, 2, 32), (2, 2, 32))


@dataclasses.dataclass(frozen=True)
class Network:
  """A multimodal network as pure closures plus its static description.

  Attributes:
    init: key -> (params, bn_state).
    apply: (params, bn_state, obs, mask, train, *, extra=None, dropout_key=None)
      -> (out (B, head_size), new_bn_state).
    extract: (params, bn_state, obs, train) -> (features dict of (B, K_i), new_bn_state); a
      sensor missing from obs gets zero features (what dropping it gives) and keeps its statistics.
    fuse: (features, mask, dropout_key=None) -> fused state (B, sum K_i), (B, sum K_i + M) with
      the mask appended (make_network's mask_input).
    trunk: (params, fused, extra=None, mask=None) -> (out (B, head_size), last hidden (B, hidden));
      a network split on a sensor needs the mask (B, M).
    sensors: the sensor names, canonical order.
    feature_widths: K_i per sensor (Python ints).
    head_size: output width.
  """

  init: Callable
  apply: Callable
  extract: Callable
  fuse: Callable
  trunk: Callable
  sensors: tuple
  feature_widths: tuple
  head_size: int


def _conv_out(size: int, convs) -> int:
  """Spatial size after VALID convolutions."""
  for kernel, stride, _ in convs:
    size = (size - kernel) // stride + 1
  return size


def feature_width(sensor: str) -> int:
  """K_i, the flattened feature width of one sensor's extractor (Python int)."""
  if sensor == "physical":
    return spec.PHYSICAL_SIZE
  if sensor == "laser":
    return _conv_out(spec.LASER_BEAMS, LASER_CONVS) * LASER_CONVS[-1][2]
  return _conv_out(spec.IMAGE_SIZE, CAMERA_CONVS) ** 2 * CAMERA_CONVS[-1][2]


def _param_specs(
  sensors, convs, n_fused: int, n_extra: int, hidden: int, head_size: int, head_init_scale: float, split: bool
) -> list:
  """Static list of (path, shape, uniform bound) for every random weight.

  Convolutions use He-uniform bounds sqrt(6 / fan_in); dense layers the DDPG
  U(-1/sqrt(fan_in), 1/sqrt(fan_in)); the head U(-head_init_scale, head_init_scale).
  With `split`, a second trunk follows under "off".
  """
  specs = []
  for s in sensors:
    if s == "physical":
      continue
    layers, in_channels, ndim = convs[s]
    for i, (kernel, _, filters) in enumerate(layers):
      fan_in = kernel**ndim * in_channels
      specs.append(((s, f"conv{i}", "w"), (kernel,) * ndim + (in_channels, filters), np.sqrt(6.0 / fan_in)))
      in_channels = filters
  for prefix in ((), ("off",)) if split else ((),):
    for name, n_in, n_out in (("fc0", n_fused, hidden), ("fc1", hidden + n_extra, hidden)):
      bound = 1 / np.sqrt(n_in)
      specs += [(prefix + (name, "w"), (n_in, n_out), bound), (prefix + (name, "b"), (n_out,), bound)]
    specs += [(prefix + ("head", "w"), (hidden, head_size), head_init_scale)]
    specs += [(prefix + ("head", "b"), (head_size,), head_init_scale)]
  return specs


def draw_params(key: PRNGKey, specs: list) -> Params:
  """All random weights from ONE uniform draw (one RNG kernel keeps compiles fast)."""
  sizes = [int(np.prod(shape)) for _, shape, _ in specs]
  flat = jax.random.uniform(key, (sum(sizes),), jnp.float32, -1.0, 1.0)
  params, offset = {}, 0
  for (path, shape, bound), size in zip(specs, sizes):
    node = params
    for part in path[:-1]:
      node = node.setdefault(part, {})
    node[path[-1]] = flat[offset : offset + size].reshape(shape) * bound
    offset += size
  return params


def _bn_channels(sensor: str, convs, normalise_physical: bool) -> tuple:
  """Channels of each batch norm of a sensor's path: one per convolution; physical: one
  over its 10 values when normalise_physical, else none."""
  if sensor == "physical":
    return (feature_width("physical"),) if normalise_physical else ()
  return tuple(filters for _, _, filters in convs[sensor][0])


def _bn_init(sensors, convs, normalise_physical: bool) -> tuple[Params, Params]:
  """Batch-norm affine parameters (scale 1, shift 0) and running stats (0, 1); none for `sensors` ()."""
  params, state = {}, {}
  for s in sensors:
    params[s], state[s] = {}, {}
    for i, channels in enumerate(_bn_channels(s, convs, normalise_physical)):
      params[s][f"bn{i}"] = {"scale": jnp.ones(channels), "bias": jnp.zeros(channels)}
      state[s][f"bn{i}"] = {"mean": jnp.zeros(channels), "var": jnp.ones(channels)}
  return params, state


def batch_norm(params: Params, state: Params, x: jax.Array, train: bool, momentum: float) -> tuple[jax.Array, Params]:
  """Batch norm over all axes but the last (channels).

  Args:
    params: {"scale": (C,), "bias": (C,)}.
    state: {"mean": (C,), "var": (C,)} running statistics.
    x: (B, ..., C) activations.
    train: Python bool; True uses batch statistics and updates `state`.
    momentum: running = momentum * running + (1 - momentum) * batch.

  Returns:
    (normalised x, new state).
  """
  if train:
    axes = tuple(range(x.ndim - 1))
    mean, var = jnp.mean(x, axes), jnp.var(x, axes)
    state = {
      "mean": momentum * state["mean"] + (1 - momentum) * mean,
      "var": momentum * state["var"] + (1 - momentum) * var,
    }
  else:
    mean, var = state["mean"], state["var"]
  y = (x - mean) * jax.lax.rsqrt(var + BN_EPS)
  return y * params["scale"] + params["bias"], state


def conv(x: jax.Array, w: jax.Array, stride: int) -> jax.Array:
  """VALID convolution, no bias, written as one matrix product where it can be.

  XLA's CPU convolutions, and above all their gradients, are slow at these small
  shapes: the camera's three layers took 143 ms per forward and backward pass at
  batch 64 against 5.9 ms as patches times a matrix. Two exact rewrites:
  stride == kernel (the camera's layers): the patches do not overlap, so a reshape
  and a dot; 1-D with another stride (the laser's): the banded matrix of the kernel,
  (W * Cin, W_out * Cout), and a dot. Anything else is lax.conv_general_dilated.

  Args:
    x: (B, *spatial, Cin) channels-last input, 1 or 2 spatial axes.
    w: (*kernel, Cin, Cout), the kernel square.
    stride: the same along every spatial axis.
  Returns:
    (B, *spatial_out, Cout), spatial_out = (spatial - kernel) // stride + 1.
  """
  ndim, k, (cin, cout) = x.ndim - 2, w.shape[0], w.shape[-2:]
  b, sizes = x.shape[0], x.shape[1:-1]
  outs = tuple((n - k) // stride + 1 for n in sizes)
  if stride == k:
    x = x[(slice(None),) + tuple(slice(0, o * k) for o in outs)]
    if ndim == 1:
      return x.reshape(b, outs[0], k * cin) @ w.reshape(k * cin, cout)
    x = x.reshape(b, outs[0], k, outs[1], k, cin).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, outs[0], outs[1], k * k * cin) @ w.reshape(k * k * cin, cout)
  if ndim == 1:
    band = np.zeros((sizes[0], outs[0], k), np.float32)  # band[o * stride + j, o, j] = 1
    for o in range(outs[0]):
      band[o * stride + np.arange(k), o, np.arange(k)] = 1.0
    matrix = jnp.einsum("wok,kic->wioc", band, w).reshape(sizes[0] * cin, outs[0] * cout)
    return (x.reshape(b, -1) @ matrix).reshape(b, outs[0], cout)
  spatial = "HW"[:ndim] if ndim == 2 else "W"
  dims = ("N" + spatial + "C", spatial + "IO", "N" + spatial + "C")
  return jax.lax.conv_general_dilated(x, w, (stride,) * ndim, "VALID", dimension_numbers=dims)


def _extractor_apply(params, state, x, convs, train, momentum):
  """Runs conv -> relu -> BN layers on channels-last x; returns (flat (B, K), state).

  Batch norm after the relu keeps the flattened features zero-mean. With conv -> BN -> relu
  the 512 camera features are all >= 0 and much alike across frames, so Adam moves all of
  a hidden unit's 512 weights the same way each step; the actor's pre-tanh outputs then
  drift by about lr * 512 * 0.4 per update and saturate within a hundred updates, for
  every observation alike (measured: steering and throttle stuck at +-1).
  """
  new_state = {}
  for i, (_, stride, _) in enumerate(convs):
    x = jax.nn.relu(conv(x, params[f"conv{i}"]["w"], stride))
    x, new_state[f"bn{i}"] = batch_norm(params[f"bn{i}"], state[f"bn{i}"], x, train, momentum)
  return x.reshape(x.shape[0], -1), new_state


def preprocess(sensor: str, x: jax.Array) -> jax.Array:
  """Raw batched observation -> scaled float32, channels last.

  Args:
    sensor: sensor name.
    x: physical (B, 10); laser (B, 4, 19); camera (B, 4, 64, 64, 3) uint8.

  Returns:
    physical (B, 10); laser (B, 19, 4); camera (B, 64, 64, 12).
  """
  x = jnp.asarray(x).astype(jnp.float32)
  if sensor == "physical":
    return x / PHYSICAL_SCALE
  if sensor == "laser":
    return jnp.swapaxes(x / LASER_SCALE, 1, 2)
  b, s, h, w, c = x.shape
  return jnp.transpose(x / CAMERA_SCALE, (0, 2, 3, 1, 4)).reshape(b, h, w, s * c)


def make_network(
  sensors: Sequence[str],
  head_size: int,
  extra_size: int = 0,
  hidden: int = 200,
  bn_momentum: float = 0.99,
  dropout_rate: float = 0.0,
  head_init_scale: float = 3e-3,
  stack: int = spec.STACK,
  fusion: str = "paper",
  split_on: str | None = None,
  mask_input: bool = False,
  extractors: bool = True,
) -> Network:
  """Builds a multimodal network.

  Args:
    sensors: non-empty subset of spec.SENSORS in canonical order.
    head_size: width of the linear output.
    extra_size: width of an extra input that joins at the second hidden layer (the
      action, for a critic, as in DDPG: Lillicrap et al. 2016); 0 for none.
    hidden: units of each of the two fully connected relu layers.
    bn_momentum: batch-norm running-statistics momentum in [0, 1).
    dropout_rate: standard inverted-Dropout rate on the fused state, used only
      when apply/fuse get a dropout_key.
    head_init_scale: head weights start in U(-scale, scale).
    stack: frames per stacked sensor (input channels of the extractors).
    fusion: "paper" or "balanced" (module docstring; sensor_dropout.block_scales).
    split_on: None, or a sensor of `sensors`: two trunks, one (params "fc0", "fc1", "head") for the
      samples whose mask has that sensor on, one (params["off"]) for those without it; `trunk`
      then needs the mask. The configurations with and without it then share only the feature
      extractors.
    mask_input: append the mask (M values, 1 = on) to the fused state, so that the trunk knows
      which sensors are off. Without it a dropped block, zeros, is also what a zero-mean block
      (batch-normalised laser or camera features) reads at its average.
    extractors: False builds the fusion and the trunk only, for a network that reads the
      features another network extracts (the DDPG actor of AgentConfig.shared_encoder); its
      params then hold no convolution or batch norm, and `extract` and `apply` raise.

  Returns:
    Network.
  """
  sensors = spec.check_sensors(sensors)
  if not 0 <= dropout_rate < 1:
    raise ValueError(f"dropout_rate must be in [0, 1), got {dropout_rate}")
  if not 0 <= bn_momentum < 1:
    raise ValueError(f"bn_momentum must be in [0, 1), got {bn_momentum}")
  if fusion not in sensor_dropout.FUSIONS:
    raise ValueError(f"fusion must be one of {sensor_dropout.FUSIONS}, got {fusion!r}")
  if split_on is not None and split_on not in sensors:
    raise ValueError(f"split_on must be one of the sensors {sensors} or None, got {split_on!r}")
  normalise_physical = fusion == "balanced"
  widths = tuple(feature_width(s) for s in sensors)
  n_fused = sum(widths) + (len(sensors) if mask_input else 0)
  convs = {"laser": (LASER_CONVS, stack, 1), "camera": (CAMERA_CONVS, 3 * stack, 2)}

  own = sensors if extractors else ()  # the sensors whose extractors this network holds
  specs = _param_specs(own, convs, n_fused, extra_size, hidden, head_size, head_init_scale, split_on is not None)

  def init(key: PRNGKey) -> tuple[Params, Params]:
    params, bn_state = _bn_init(own, convs, normalise_physical)
    drawn = draw_params(key, specs)
    for s in own:
      params[s].update(drawn.pop(s, {}))
    return {**params, **drawn}, bn_state

  def extract(params: Params, bn_state: Params, obs: Obs, train: bool):
    if not extractors:
      raise ValueError("this network has no feature extractors (extractors=False): fuse another network's features")
    features, new_state = {}, {}
    batch = next(iter(obs.values())).shape[0]
    for s, width in zip(sensors, widths):
      if s not in obs:  # a sensor left out of the minibatch: zero features (a dropped block), statistics kept
        features[s], new_state[s] = jnp.zeros((batch, width), jnp.float32), bn_state[s]
        continue
      x = preprocess(s, obs[s])
      if s == "physical" and normalise_physical:
        x, bn = batch_norm(params[s]["bn0"], bn_state[s]["bn0"], x, train, bn_momentum)
        features[s], new_state[s] = x, {"bn0": bn}
      elif s == "physical":
        features[s], new_state[s] = x, {}
      else:
        features[s], new_state[s] = _extractor_apply(params[s], bn_state[s], x, convs[s][0], train, bn_momentum)
    return features, new_state

  def fuse(features, mask: jax.Array, dropout_key: PRNGKey | None = None) -> jax.Array:
    scales = sensor_dropout.block_scales(mask, widths, fusion)  # (B, M)
    fused = jnp.concatenate(
      [features[s] * scales[:, i : i + 1] for i, s in enumerate(sensors)], axis=-1
    )  # (B, sum K_i)
    if dropout_key is not None and dropout_rate > 0:
      keep = jax.random.bernoulli(dropout_key, 1.0 - dropout_rate, fused.shape)
      fused = jnp.where(keep, fused / (1.0 - dropout_rate), 0.0)
    if mask_input:
      fused = jnp.concatenate([fused, mask.astype(jnp.float32)], axis=-1)  # (B, sum K_i + M)
    return fused

  def dense(params: Params, fused: jax.Array, extra: jax.Array | None):
    x = jax.nn.relu(fused @ params["fc0"]["w"] + params["fc0"]["b"])
    if extra is not None:  # the action joins after the first layer, beside 200 units, not 574 features
      x = jnp.concatenate([x, extra], axis=-1)  # (B, hidden + E)
    last = jax.nn.relu(x @ params["fc1"]["w"] + params["fc1"]["b"])
    return last @ params["head"]["w"] + params["head"]["b"], last

  def trunk(params: Params, fused: jax.Array, extra: jax.Array | None = None, mask: jax.Array | None = None):
    if split_on is None:
      return dense(params, fused, extra)
    if mask is None:
      raise ValueError(f"a network split on {split_on!r} needs the mask to choose each sample's trunk")
    on = mask[:, sensors.index(split_on), None] > 0  # (B, 1)
    (out_on, last_on), (out_off, last_off) = dense(params, fused, extra), dense(params["off"], fused, extra)
    return jnp.where(on, out_on, out_off), jnp.where(on, last_on, last_off)

  def apply(params, bn_state, obs, mask, train, *, extra=None, dropout_key=None):
    features, new_state = extract(params, bn_state, obs, train)
    out, _ = trunk(params, fuse(features, mask, dropout_key), extra, mask)
    return out, new_state

  return Network(
    init=init,
    apply=apply,
    extract=extract,
    fuse=fuse,
    trunk=trunk,
    sensors=sensors,
    feature_widths=widths,
    head_size=head_size,
  )
