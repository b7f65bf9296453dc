"""Data parallelism with jax.sharding: one Mesh axis 'data' over every device of every process;
batches sharded on their leading axis, the train state replicated. The same code runs on 1 device.
XLA inserts the gradient all-reduce; there is no pmap / psum here.
"""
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
