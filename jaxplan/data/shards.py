"""Fixed-shape sample shards: one compressed `.npz` per input file, one array per Batch field.

Why npz rather than ArrayRecord: every Sample has the same shapes, so a shard is just the Batch
fields stacked along a leading axis; numpy reads it with no extra dependency, and grain can wrap
it as a random-access source (the training pipeline's job). Floats are stored as float32.
"""
import os

import numpy as np

from jaxplan.batch import FIELDS, Batch


def write_shard(path, samples):
  """Atomically writes samples (numpy Batches without the leading axis) to `path`."""
  arrays = {}
  for f in FIELDS:
    a = np.stack([getattr(s, f) for s in samples])
    arrays[f] = a.astype(np.float32) if a.dtype == np.float64 else a
  tmp = str(path) + '.tmp.npz'
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)


def read_shard(path, as_jax: bool = False) -> Batch:
  """A shard as one Batch [N, ...] (numpy by default)."""
  with np.load(path) as z:
    missing = [f for f in FIELDS if f not in z.files]
    if missing:
      raise ValueError(f'{path}: not a sample shard (missing {missing[:3]})')
    b = Batch(**{f: z[f] for f in FIELDS})
  return _to_jax(b) if as_jax else b


def _to_jax(b):
  import jax.numpy as jnp
  return Batch(**{f: jnp.asarray(getattr(b, f)) for f in FIELDS})
