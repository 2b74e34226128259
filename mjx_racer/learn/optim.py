"""Pure-JAX optimisation helpers: Adam with bias correction, global-norm gradient clipping and
Polyak averaging.

`adam(lr)` returns an init/update pair shaped like an optax GradientTransformation
(Kingma & Ba 2015, Algorithm 1, epsilon outside the square root, as optax.adam):

  m_t = b1 m_{t-1} + (1 - b1) g        v_t = b2 v_{t-1} + (1 - b2) g^2
  update = -lr * (m_t / (1 - b1^t)) / (sqrt(v_t / (1 - b2^t)) + eps)

`lazy_where_zero` keeps every entry whose gradient is exactly zero as it is, moments included (a
lazy Adam): an update that cannot reach some parameters then leaves them alone instead of
stepping them on the momentum of earlier updates.
"""

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from mjx_racer.types import Params


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdamState:
  """Adam moments.

  Attributes:
    mu: first-moment estimate, same pytree as params.
    nu: second-moment estimate, same pytree as params.
    count: () int32 number of updates applied.
  """

  mu: Params
  nu: Params
  count: jax.Array


@dataclasses.dataclass(frozen=True)
class Optimizer:
  """An init/update pair.

  Attributes:
    init: params -> AdamState.
    update: (grads, state) -> (updates, new_state); add updates to params.
  """

  init: Callable[[Params], AdamState]
  update: Callable[[Params, AdamState], tuple[Params, AdamState]]


def adam(learning_rate: float, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> Optimizer:
  """Adam with bias correction.

  Args:
    learning_rate: step size (Python float).
    b1: first-moment decay.
    b2: second-moment decay.
    eps: added to the root of the corrected second moment.

  Returns:
    Optimizer whose update returns updates to ADD to the params.
  """
  if not learning_rate > 0:
    raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
  if not (0 <= b1 < 1 and 0 <= b2 < 1):
    raise ValueError(f"b1 and b2 must be in [0, 1), got b1={b1}, b2={b2}")

  def init(params: Params) -> AdamState:
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return AdamState(mu=zeros, nu=jax.tree_util.tree_map(jnp.zeros_like, params), count=jnp.zeros((), jnp.int32))

  def update(grads: Params, state: AdamState) -> tuple[Params, AdamState]:
    tmap = jax.tree_util.tree_map
    # Same operation order as optax.scale_by_adam + scale(-lr), so rounding matches.
    mu = tmap(lambda g, m: (1 - b1) * g + b1 * m, grads, state.mu)
    nu = tmap(lambda g, v: (1 - b2) * jnp.square(g) + b2 * v, grads, state.nu)
    count = state.count + 1
    c1, c2 = 1 - b1**count, 1 - b2**count
    updates = tmap(lambda m, v: -learning_rate * ((m / c1) / (jnp.sqrt(v / c2) + eps)), mu, nu)
    return updates, AdamState(mu=mu, nu=nu, count=count)

  return Optimizer(init=init, update=update)


def global_norm(tree: Params) -> jax.Array:
  """() L2 norm over every leaf of `tree`."""
  return jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(tree)))


def clip_by_global_norm(grads: Params, max_norm: float, norm: jax.Array | None = None) -> Params:
  """grads scaled by min(1, max_norm / ||grads||) (the global L2 norm over every leaf, as
  optax.clip_by_global_norm); max_norm <= 0 returns grads unchanged. `norm`: global_norm(grads)
  when the caller already has it."""
  if max_norm <= 0:
    return grads
  norm = global_norm(grads) if norm is None else norm
  scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-30))
  return jax.tree_util.tree_map(lambda g: (g * scale).astype(g.dtype), grads)


def apply_updates(params: Params, updates: Params) -> Params:
  """params + updates, leaf by leaf (keeps each leaf's dtype)."""
  return jax.tree_util.tree_map(lambda p, u: (p + u).astype(p.dtype), params, updates)


def lazy_where_zero(grads: Params, updates: Params, new: AdamState, old: AdamState) -> tuple[Params, AdamState]:
  """(updates, state) of an Adam step with every entry whose gradient is exactly zero left as in `old`."""
  tmap = jax.tree_util.tree_map
  idle = tmap(lambda g: g == 0, grads)

  def keep(new_tree, old_tree):
    return tmap(lambda i, n, o: jnp.where(i, o, n), idle, new_tree, old_tree)

  updates = tmap(lambda i, u: jnp.where(i, jnp.zeros_like(u), u), idle, updates)
  return updates, AdamState(mu=keep(new.mu, old.mu), nu=keep(new.nu, old.nu), count=new.count)


def polyak(target: Params, online: Params, tau: float | jax.Array, before: Params | None = None) -> Params:
  """Soft target update: (1 - tau) * target + tau * online.

  Args:
    target: target-network pytree.
    online: online-network pytree of the same structure.
    tau: mixing weight in [0, 1]; 1 copies the online network.
    before: the online pytree before the update, or None. Given, only the entries of `online`
      that differ from it move their targets (a target follows only its own parameters' updates).

  Returns:
    The new target pytree.
  """

  def mix(t, o):
    return (1 - tau) * t + tau * o

  if before is None:
    return jax.tree_util.tree_map(mix, target, online)
  return jax.tree_util.tree_map(lambda t, o, b: jnp.where(o != b, mix(t, o), t), target, online, before)
