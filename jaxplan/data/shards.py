"""Fixed-shape sample shards: one compressed `.npz` per input file, one array per Batch field.

Why npz rather than ArrayRecord: every Sample has the same shapes, so a shard is just the Batch
fields stacked along a leading axis; numpy reads it with no extra dependency, and grain can wrap
it as a random-access source (the training pipeline's job). Floats are stored as float32.
"""
import os
import threading
import zipfile
import zlib

import numpy as np

from jaxplan.batch import FIELDS, Batch

PARTIAL = '.partial'   # a shard being written; never matches the readers' *.npz


class ShardError(ValueError):
  """A shard that cannot be used; the message names the file and what is wrong."""


def expected_shapes(fcfg) -> dict:
  """Per-sample shape of every Batch field for a FeatureConfig (without the leading axis)."""
  a = fcfg.num_agents + 1
  return {'agents': (a, fcfg.history, 5), 'agents_valid': (a, fcfg.history),
          'agents_type': (a,), 'agents_size': (a, 2), 'future': (a, fcfg.future, 5),
          'future_valid': (a, fcfg.future),
          'lanes': (fcfg.max_lanes, fcfg.points_per_segment, 5), 'lanes_valid': (fcfg.max_lanes,),
          'lane_edges': (fcfg.max_lanes, fcfg.max_lanes),
          'crosswalks': (fcfg.max_crosswalks, fcfg.crosswalk_points, 2),
          'crosswalks_valid': (fcfg.max_crosswalks,), 'route': (fcfg.route_points, 3),
          'speed_limit': (), 'local_lanes': (a, fcfg.local_lanes, fcfg.local_points, 4),
          'local_lanes_valid': (a, fcfg.local_lanes)}


# value field -> (mask field or None, how many leading mask axes the value has beyond it)
_FINITE = {'agents': 'agents_valid', 'future': 'future_valid', 'lanes': 'lanes_valid',
           'crosswalks': 'crosswalks_valid', 'local_lanes': 'local_lanes_valid',
           'route': None, 'speed_limit': None}


# np.load parses every member's header with ast.literal_eval, and CPython 3.11's AST builder
# keeps one recursion-depth counter for all threads (cpython gh-106905): two threads parsing at
# once can raise "SystemError: AST constructor recursion depth mismatch". The input pipeline
# reads shards from grain's prefetch threads (seen here mid-training), so reads take turns.
READ_LOCK = threading.Lock()


def load_arrays(path) -> dict:
  """{field: array [N, ...]} of a shard; any read error is a ShardError naming the file.
  Thread-safe (reads hold READ_LOCK)."""
  try:
    with READ_LOCK, np.load(path) as z:
      missing = [f for f in FIELDS if f not in z.files]
      if missing:
        raise ShardError(f'{path}: not a sample shard (missing fields {missing[:3]})')
      return {f: z[f] for f in FIELDS}
  except ShardError:
    raise
  except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as e:
    raise ShardError(f'{path}: unreadable shard ({type(e).__name__}: {e})') from None


def load_checked(path, shapes: dict = None) -> dict:
  """Reads a shard and checks it: every zip member's CRC, all Batch fields present with one
  leading length, per-sample shapes equal to `shapes` (see `expected_shapes`) when given, and
  finite values wherever they are valid (positions, futures, lanes, crosswalks, the route, the
  speed limit and the sizes of agents valid now). Raises ShardError naming the file, the field
  and the sample. Returns {field: array [N, ...]}."""
  try:
    with zipfile.ZipFile(path) as zf:
      bad = zf.testzip()
  except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
    raise ShardError(f'{path}: unreadable shard ({type(e).__name__}: {e})') from None
  if bad is not None:
    raise ShardError(f'{path}: corrupt member {bad!r} (CRC mismatch)')
  arrays = load_arrays(path)
  n = {f: len(a) if a.ndim else -1 for f, a in arrays.items()}
  if len(set(n.values())) != 1:
    raise ShardError(f'{path}: fields have different numbers of samples: {n}')
  if shapes is not None:
    for f, want in shapes.items():
      got = arrays[f].shape[1:]
      if tuple(got) != tuple(want):
        raise ShardError(f'{path}: field {f!r} has per-sample shape {tuple(got)}, the config '
                         f'expects {tuple(want)} (converted with other data settings?)')
  current = arrays['agents_valid'][:, :, -1]
  checks = [(f, arrays[f], None if m is None else arrays[m]) for f, m in _FINITE.items()]
  checks.append(('agents_size', arrays['agents_size'], current))
  for f, value, mask in checks:
    ok = np.isfinite(value)
    if mask is not None:
      m = mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim))
      ok = ok | ~m
    if not ok.all():
      bad = np.argwhere(~ok)[0]
      raise ShardError(f'{path}: non-finite {f!r} where valid (sample {bad[0]}, index '
                       f'{tuple(int(i) for i in bad[1:])})')
  return arrays


def write_shard(path, samples):
  """Atomically writes samples (numpy Batches without the leading axis) to `path`."""
  arrays = {}
  for f in FIELDS:
    a = np.stack([getattr(s, f) for s in samples])
    arrays[f] = a.astype(np.float32) if a.dtype == np.float64 else a
  # an interrupted write leaves a name no reader matches; one per process, so two processes
  # filling the same cache at once never write into one file
  tmp = f'{path}.{os.getpid()}{PARTIAL}'
  with open(tmp, 'wb') as f:
    np.savez_compressed(f, **arrays)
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
