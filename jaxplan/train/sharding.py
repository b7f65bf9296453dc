"""Data parallelism with jax.sharding: one Mesh axis 'data' over every device of every process;
batches sharded on their leading axis, the train state replicated. The same code runs on 1 device.
XLA inserts the gradient all-reduce; there is no pmap / psum here.
"""
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxplan.batch import Batch


def make_mesh(devices=None) -> Mesh:
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), ('data',))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P('data'))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def shard_batch(arrays: dict, mesh: Mesh) -> Batch:
  """Per-process numpy arrays [b, ...] -> a global Batch [b * processes, ...] sharded on 'data'."""
  sh = batch_sharding(mesh)
  return Batch(**{k: jax.make_array_from_process_local_data(sh, np.asarray(v))
                  for k, v in arrays.items()})


def replicate(tree, mesh: Mesh):
  return jax.device_put(tree, replicated(mesh))


# Environment variables that mean "several processes were launched": JAX's own coordinator
# settings, SLURM and Open MPI (the launchers jax.distributed detects).
_MULTI_PROCESS_ENV = ('JAX_COORDINATOR_ADDRESS', 'JAX_NUM_PROCESSES', 'SLURM_NTASKS',
                      'OMPI_COMM_WORLD_SIZE')


def initialize_distributed(env=None, initialize=None) -> bool:
  """Calls jax.distributed.initialize() when the environment says several processes were
  launched (returns True), and does nothing for a single process (returns False). A failure of
  a real multi-process launch is raised with what was found, never swallowed."""
  env = os.environ if env is None else env
  found = {k: env[k] for k in _MULTI_PROCESS_ENV if k in env}
  if not found or all(k in ('SLURM_NTASKS', 'OMPI_COMM_WORLD_SIZE') and v == '1'
                      for k, v in found.items()):
    return False
  initialize = initialize or jax.distributed.initialize
  try:
    initialize()
  except Exception as e:  # noqa: BLE001 (re-raised with context)
    raise RuntimeError(f'jax.distributed.initialize() failed for a multi-process launch '
                       f'({found}): {e}') from e
  return True
