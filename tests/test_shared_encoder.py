"""AgentConfig.shared_encoder: the DDPG actor reads the critic's feature extractors.

The reference is the agent with separate extractors whose actor holds copies of the critic's:
its losses and actions must be the shared agent's, while only the critic's loss trains the
shared extractors and one update runs the camera through fewer passes.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_racer.learn import agents, networks
from test_agents import _batch, _leaves_close

SENSORS = ("physical", "laser")
BASE = dict(dropout="sensor", aux_weight=0.3, head_init_scale=1.0, hidden=16)


def _paired_states(config_kwargs, key=0):
  """(separate agent, its state, shared agent, its state): the separate actor's extractors are
  copies of the critic's, and the shared actor holds the separate actor's trunk."""
  separate = agents.make_agent(agents.AgentConfig(**config_kwargs), SENSORS)
  shared = agents.make_agent(agents.AgentConfig(shared_encoder=True, **config_kwargs), SENSORS)
  state = separate.init(jax.random.key(key))
  critic, critic_bn = state.params["critic"], state.bn_state["critic"]
  copied = {**state.params["actor"], **{s: critic[s] for s in SENSORS}}
  params = {**state.params, "actor": copied}
  bn = {**state.bn_state, "actor": {s: critic_bn[s] for s in SENSORS}}
  state = dataclasses.replace(state, params=params, target_params=params, bn_state=bn, target_bn_state=bn)
  trunk = {k: v for k, v in copied.items() if k not in SENSORS}
  sparams = {**params, "actor": trunk}
  sbn = {**bn, "actor": {}}
  fresh = shared.init(jax.random.key(1))
  sstate = dataclasses.replace(
    fresh, params=sparams, target_params=sparams, bn_state=sbn, target_bn_state=sbn
  )  # fresh Adam states: they fit the trunk-only actor
  assert jax.tree_util.tree_structure(sparams) == jax.tree_util.tree_structure(fresh.params)
  return separate, state, shared, sstate


def test_network_without_extractors_holds_only_the_trunk():
  net = networks.make_network(("physical", "laser", "camera"), head_size=2, hidden=8, extractors=False)
  params, bn = net.init(jax.random.key(0))
  assert set(params) == {"fc0", "fc1", "head"} and bn == {}
  assert params["fc0"]["w"].shape == (10 + 52 + 512, 8)  # it fuses the same blocks
  with pytest.raises(ValueError, match="no feature extractors"):
    net.extract(params, bn, {"physical": np.zeros((1, 10), np.float32)}, False)


@pytest.mark.parametrize("objective", ["sampled", "all"])
def test_shared_losses_and_actions_equal_separate_extractors_holding_the_critics(objective):
  """With the actor's extractors equal to the critic's, the two agents compute the same actions,
  critic loss and actor loss (auxiliary loss included)."""
  separate, state, shared, sstate = _paired_states(dict(BASE, sd_objective=objective), key=3)
  batch = _batch(3)
  mask = np.array([[True, False], [False, True], [True, True], [True, True]] * 2)
  np.testing.assert_allclose(
    separate.act_batch(state, batch.obs, mask), shared.act_batch(sstate, batch.obs, mask), rtol=1e-5, atol=1e-6
  )
  c_sep = separate.loss_fns["critic"](state.params["critic"], state, batch, mask, None)
  c_sh = shared.loss_fns["critic"](sstate.params["critic"], sstate, batch, mask, None)
  assert float(c_sh[0]) == pytest.approx(float(c_sep[0]), rel=1e-5)
  assert _leaves_close(c_sh[1][0], c_sep[1][0])  # the critic's batch-norm statistics
  a_mask = None if objective == "all" else mask
  a_sep = separate.loss_fns["actor"](state.params, state, batch, a_mask, None)
  a_sh = shared.loss_fns["actor"](sstate.params, sstate, batch, a_mask, None, True, "critic", c_sh[1][2])
  assert float(a_sh[0]) == pytest.approx(float(a_sep[0]), rel=1e-5)
  assert float(a_sh[1][1]["aux_loss"]) == pytest.approx(float(a_sep[1][1]["aux_loss"]), rel=1e-5)
  assert float(a_sh[1][1]["aux_loss"]) > 0


def test_only_the_critic_loss_trains_the_shared_extractors():
  _, _, shared, state = _paired_states(BASE, key=4)
  batch, mask = _batch(4), np.array([[True, False]] * 4 + [[True, True]] * 4)
  grads = jax.grad(lambda p: shared.loss_fns["actor"](p, state, batch, mask, None)[0])(state.params)
  assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads["critic"]))
  assert float(jnp.abs(grads["actor"]["fc0"]["w"]).max()) > 0.0
  new, _ = jax.jit(shared.update)(state, batch, jax.random.key(5))
  before, after = state.params["critic"]["laser"]["conv0"]["w"], new.params["critic"]["laser"]["conv0"]["w"]
  assert not np.allclose(before, after)  # the critic's step moves them
  assert not np.allclose(
    state.target_params["critic"]["laser"]["conv0"]["w"], new.target_params["critic"]["laser"]["conv0"]["w"]
  )
  assert set(new.params["actor"]) == {"fc0", "fc1", "head"}


def _camera_passes(jaxpr) -> int:
  """Matrix products of the camera's first convolution (4x4 patches of 12 channels: 192 wide),
  forward or backward, in a jaxpr and the jaxprs inside it."""
  count = 0
  for eqn in jaxpr.eqns:
    if eqn.primitive.name == "dot_general" and any(192 in getattr(v.aval, "shape", ()) for v in eqn.invars):
      count += 1
    for param in eqn.params.values():
      inner = getattr(param, "jaxpr", None)
      if inner is not None:
        count += _camera_passes(getattr(inner, "jaxpr", inner))
  return count


@pytest.mark.parametrize("aux_weight, separate, shared", [(0.0, 7, 3), (0.3, 9, 4)])
def test_one_update_runs_the_camera_through_fewer_passes(aux_weight, separate, shared):
  """Separate: actor, critic (twice: its loss and the actor's) and both targets forward, actor and
  critic backward; shared: the critic on s and the target critic on s' forward, the critic
  backward (the auxiliary loss adds the targets on s: two passes, one shared)."""
  sensors = ("physical", "laser", "camera")
  batch = _batch(0, 4, sensors)
  counts = []
  for flag in (False, True):
    agent = agents.make_agent(agents.AgentConfig(**dict(BASE, aux_weight=aux_weight), shared_encoder=flag), sensors)
    state = jax.eval_shape(agent.init, jax.random.key(0))
    counts.append(_camera_passes(jax.make_jaxpr(agent.update)(state, batch, jax.random.key(1)).jaxpr))
  assert counts == [separate, shared]
