"""Agents: DDPG and NAF from shared code, chosen by `AgentConfig.algo`.

agent = make_agent(AgentConfig(algo="naf", dropout="sensor"), ("physical", "laser"))
state = agent.init(key)
action = agent.act(state, obs, mask)                  # one env, mask (M,) bool
state, metrics = agent.update(state, batch, key)      # batch: replay.Transition
"""

from mjx_racer.learn.agents.common import Agent, AgentConfig, TrainState
from mjx_racer.learn.agents.ddpg import make_ddpg
from mjx_racer.learn.agents.naf import make_naf
from mjx_racer.sim import spec

__all__ = ["Agent", "AgentConfig", "TrainState", "make_agent"]


def make_agent(config: AgentConfig, sensors=spec.SENSORS) -> Agent:
  """Builds the agent named by config.algo for a sensor subset.

  Args:
    config: AgentConfig (validated here).
    sensors: non-empty subset of spec.SENSORS in canonical order.

  Returns:
    Agent (frozen dataclass of pure closures; jit them at the call site).
  """
  sensors = spec.check_sensors(sensors)
  config.validate(len(sensors))
  return make_ddpg(config, sensors) if config.algo == "ddpg" else make_naf(config, sensors)
