"""The meta-controller baseline (paper section 5.2): an MLP that picks one of K uni-modal policies.

meta = make_meta_controller((200, 200, 200))               # the last hidden layers of K = 3 policies
logits = meta.apply(params, states)                        # (B, K)
action = meta_select(logits, actions)                      # actions (B, K, A) -> (B, A)
"""

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_racer.learn import networks
from mjx_racer.types import Params


@dataclasses.dataclass(frozen=True)
class MetaController:
  """Meta-controller baseline (paper section 5.2): picks one of K uni-modal policies.

  Attributes:
    init: key -> params.
    apply: (params, states) -> logits (B, K); states is a list of K arrays (B, D_k),
      the processed states of the K trained uni-modal policies.
  """

  init: Callable
  apply: Callable


def make_meta_controller(state_widths: Sequence[int], hidden: int = 200) -> MetaController:
  """An MLP [states concatenated] -> fc hidden relu -> K logits (softmax = choice).

  Args:
    state_widths: D_k of each uni-modal policy's processed state (e.g. its last
      hidden layer from Agent.policy_features).
    hidden: units of the hidden layer.

  Returns:
    MetaController.
  """
  widths = tuple(int(w) for w in state_widths)
  if len(widths) < 2 or min(widths) < 1:
    raise ValueError(f"state_widths needs >= 2 positive widths, got {state_widths}")
  specs = [
    (("fc0", "w"), (sum(widths), hidden), 1 / np.sqrt(sum(widths))),
    (("fc0", "b"), (hidden,), 1 / np.sqrt(sum(widths))),
    (("head", "w"), (hidden, len(widths)), 1 / np.sqrt(hidden)),
    (("head", "b"), (len(widths),), 1 / np.sqrt(hidden)),
  ]

  def apply(params: Params, states: Sequence[jax.Array]) -> jax.Array:
    x = jnp.concatenate(list(states), axis=-1)  # (B, sum D_k)
    x = jax.nn.relu(x @ params["fc0"]["w"] + params["fc0"]["b"])
    return x @ params["head"]["w"] + params["head"]["b"]

  return MetaController(init=lambda key: networks.draw_params(key, specs), apply=apply)


def meta_controller_loss(
  logits: jax.Array, q_values: jax.Array, weight: jax.Array | None = None, kind: str = "expected_q"
) -> jax.Array:
  """Training objective of the meta-controller.

  Args:
    logits: (B, K) meta-controller outputs.
    q_values: (B, K) critic estimates Q_k(s, mu_k(s)) of each uni-modal policy's action
      (treated as constants).
    weight: optional (B,) sample weights.
    kind: 'expected_q' maximises sum_k softmax_k Q_k; 'xent' is cross-entropy
      against argmax_k Q_k.

  Returns:
    () scalar loss to minimise.
  """
  q = jax.lax.stop_gradient(q_values)
  logp = jax.nn.log_softmax(logits, axis=-1)
  if kind == "expected_q":
    per_sample = -jnp.sum(jnp.exp(logp) * q, axis=-1)
  elif kind == "xent":
    per_sample = -jnp.take_along_axis(logp, jnp.argmax(q, axis=-1)[:, None], axis=-1)[:, 0]
  else:
    raise ValueError(f"kind must be 'expected_q' or 'xent', got {kind!r}")
  w = jnp.ones(q.shape[:1]) if weight is None else weight
  return jnp.sum(w * per_sample) / jnp.maximum(jnp.sum(w), 1.0)


def meta_select(logits: jax.Array, actions: jax.Array) -> jax.Array:
  """Action of the chosen policy: logits (B, K), actions (B, K, A) -> (B, A)."""
  return jnp.take_along_axis(actions, jnp.argmax(logits, -1)[:, None, None], axis=1)[:, 0]
