"""The device mesh of a run, where each Carry leaf lies on it, and the vmap over seeds.

Devices (`--devices D`, default all; under jax.distributed the devices of every
process): every env-indexed leaf of the carry (env states, OU, masks, episode
stats, the replay ring's env axis) is split into D blocks of N/D consecutive envs;
parameters, optimizer state, the key and the ring pointer are replicated. The run
does not depend on D but through floating-point reduction order:
- the step's randomness is drawn for all N envs at once as global arrays and split
  with the envs (threefry is partitionable: env i gets the same numbers however the
  array is split); nothing inside the shard_map draws;
- the minibatch is stratified over envs (replay.stratified_sample: S = gcd(B, N)
  strata of N/S envs with B/S samples each) from one key on every device, so device
  d draws exactly samples d*B/D .. (d+1)*B/D - 1 of the minibatch one device would
  draw; D must therefore divide both N and B (make_mesh says so otherwise);
- the update runs on the whole minibatch, split over the devices with the parameters
  replicated, under jit's SPMD partitioner rather than inside shard_map. It turns
  the gradient of a minibatch mean into per-device partial sums plus an all-reduce
  (what lax.pmean of per-device gradients does) and does the same for every other
  minibatch reduction the agents make: batch-norm statistics, weighted means (a
  truncated sample weighs 0) and the best configuration of the auxiliary loss. A
  per-device loss with pmean'd gradients would compute those from B/D samples, and
  the run would depend on D.
Checkpoints hold whole (gathered) arrays, so a run resumes on any D.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mjx_racer.training import config as config_lib
from mjx_racer.training.carry import Carry

AXIS = "dev"
"""Name of the device-mesh axis the envs, the replay ring and the minibatch are split over."""


@dataclasses.dataclass(frozen=True)
class Layout:
  """How one seed's Carry lies on the device mesh.

  Attributes:
    mesh: 1-D jax.sharding.Mesh, axis AXIS, D devices.
    specs: Carry of PartitionSpecs (one seed, no seed axis): env-indexed leaves split over AXIS.
  """

  mesh: Mesh
  specs: Carry

  def shardings(self, seed_axis: bool = True) -> Carry:
    """Carry of NamedShardings, with the leading seed axis of the jitted functions' carry or without."""
    lead = (None,) if seed_axis else ()
    return jax.tree_util.tree_map(
      lambda s: NamedSharding(self.mesh, P(*lead, *s)), self.specs, is_leaf=lambda x: isinstance(x, P)
    )


def leaf_spec(path, _) -> P:
  """Replicated: agent state, key, ring pointer; split over AXIS: the env axis of everything else."""
  name = jax.tree_util.keystr(path)
  if name.startswith((".train_state", ".key", ".buffer.insert_pos", ".buffer.count")):
    return P()
  return P(None, AXIS) if name.startswith(".buffer") else P(AXIS)


def make_mesh(config: config_lib.TrainConfig, devices: int | None = None) -> Mesh:
  """The 1-D device mesh of a run; ValueError when the envs or the minibatch cannot be split.

  Args:
    config: validated TrainConfig.
    devices: D, None = every device (jax.device_count(): the local ones, or those of all
      processes under jax.distributed, D / process_count from each).
  Returns:
    Mesh over D devices, axis AXIS.
  """
  available, processes = jax.device_count(), jax.process_count()
  d = available if devices is None else devices
  if not (isinstance(d, int) and 1 <= d <= available):
    raise ValueError(f"--devices must be between 1 and the {available} available device(s), got {d!r}")
  per_process = d // processes
  if per_process * processes != d or per_process > jax.local_device_count():
    raise ValueError(
      f"--devices {d} must be a multiple of the {processes} processes, at most {jax.local_device_count()} per process"
    )
  for name, value, what in (
    ("num_envs", config.num_envs, "steps num_envs / devices envs"),
    ("batch_size", config.batch_size, "samples batch_size / devices of each minibatch"),
  ):
    if value % d:
      raise ValueError(
        f"{name} ({value}) must be divisible by the device count {d}: each device {what}; "
        f"choose another --devices or --{name.replace('_', '-')}"
      )
  chosen = [
    dev
    for p in range(processes)
    for dev in sorted((x for x in jax.devices() if x.process_index == p), key=lambda x: x.id)[:per_process]
  ]
  return Mesh(np.array(chosen), (AXIS,))


def over_seeds(fn: Callable, seeds: int, extra_args: int = 0, mapped_args: int = 0) -> Callable:
  """vmap over the leading seed axis of the first argument (and of the `mapped_args` after it; the
  `extra_args` after those are shared); with K = 1 the axis is squeezed instead, so the lax.cond's
  inside stay real branches (vmap turns them into selects)."""
  lead = 1 + mapped_args
  if seeds > 1:
    return jax.vmap(fn, in_axes=(0,) * lead + (None,) * extra_args)

  def single(*args):
    squeezed = [jax.tree_util.tree_map(lambda x: x[0], a) for a in args[:lead]]
    out = fn(*squeezed, *args[lead:])
    return jax.tree_util.tree_map(lambda x: x[None], out)

  return single
