"""On-device replay: each frame stored once (replay.buffer), stacks and n-step returns rebuilt when sampled.

    buffer = replay.init(capacity, num_envs, example_obs)         # every leaf (capacity, num_envs, ...)
    buffer = replay.insert(buffer, replay.StepData(obs, action, reward, done, truncation, is_first))
    batch = replay.sample(buffer, key, batch_size, gamma, n_step)  # a Transition, leading dim B

Sampling, its stacks across episode boundaries and its n-step returns are in replay.sampling.
"""

from mjx_racer.learn.replay.buffer import ReplayBuffer, StepData, bytes_per_transition, init, insert
from mjx_racer.learn.replay.sampling import Transition, num_sampleable, num_strata, sample, stratified_sample

__all__ = [
  "ReplayBuffer",
  "StepData",
  "Transition",
  "bytes_per_transition",
  "init",
  "insert",
  "num_sampleable",
  "num_strata",
  "sample",
  "stratified_sample",
]
