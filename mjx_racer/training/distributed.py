"""Multi-process runs (host code): jax.distributed set-up and what processes other than 0 do."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mjx_racer.training.sharding import AXIS


def _env_int(name: str) -> int | None:
  """The integer in environment variable `name`, None when it is not set."""
  text = os.environ.get(name)
  try:
    return None if text is None else int(text)
  except ValueError:
    raise ValueError(f"{name} must be an integer, got {text!r}") from None


def init_distributed(
  coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> bool:
  """Host only: jax.distributed.initialize for a multi-process run; must come before JAX uses a device.

  Each argument left None is read from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID.
  Returns False (nothing done) when none of the three is given; ValueError when only some are.
  """
  coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
  num_processes = _env_int("JAX_NUM_PROCESSES") if num_processes is None else num_processes
  process_id = _env_int("JAX_PROCESS_ID") if process_id is None else process_id
  given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
  if all(v is None for v in given.values()):
    return False
  missing = [k for k, v in given.items() if v is None]
  if missing:
    raise ValueError(
      f"a multi-process run needs --coordinator, --num-processes and --process-id (or "
      f"JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); missing {missing[0]}"
    )
  if num_processes < 1 or not 0 <= process_id < num_processes:
    raise ValueError(
      f"--process-id must be in 0 .. --num-processes - 1 and --num-processes >= 1, got {process_id} and {num_processes}"
    )
  jax.distributed.initialize(coordinator, num_processes, process_id)
  return True


class NoLogger:
  """Host only: the logger of processes other than 0 under jax.distributed (process 0 writes the run folder)."""

  def add_chunk(self, summary: dict) -> None:
    pass

  def add_eval(self, result: dict) -> None:
    pass

  def write_rows(self, env_steps: int) -> None:
    pass

  def progress(self, *args) -> None:
    pass

  def state(self) -> dict:
    return {}

  def close(self) -> None:
    pass


def connect_processes(mesh: Mesh) -> None:
  """Host only: under jax.distributed, one tiny collective over the mesh while the processes are still in
  step. It sets up the CPU collectives (gloo), whose first rendezvous gives up after 30 s, less than the
  processes' compile times of the first chunk may differ by; once set up, they wait as long as needed."""
  if jax.process_count() == 1:
    return
  ones = jax.make_array_from_callback(
    (mesh.size,), NamedSharding(mesh, P(AXIS)), lambda index: np.ones(mesh.size, np.int32)[index]
  )
  jax.block_until_ready(jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, P()))(ones))


def any_process(flag: bool) -> bool:
  """Host only: True when `flag` is set on any process (every process must call it)."""
  if jax.process_count() == 1:
    return flag
  return bool(np.any(multihost_utils.process_allgather(np.array([flag]))))
