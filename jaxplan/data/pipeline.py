"""Input pipeline: grain datasets over sample shards (converted WOMD / AV2, or a cached synthetic
pool), deterministic shuffling by seed, per-process sharding, checkpointable iterator state.

    source = make_source(config, 'train')          # random access: len(source), source[i] -> dict
    it = train_iterator(source, config)            # infinite, batches of the per-process batch
    batch = to_batch(next(it))                     # Batch [B, ...] (numpy)
    state = it.get_state(); it.set_state(state)    # exact resume (saved with the checkpoint)

The synthetic default generates its scenes once (parallel workers, `jaxplan.data.convert`) into
`input.cache_dir/synthetic-<hash>/<split>` and reuses them; the hash covers the feature config,
the seeds and the generator's code (synthetic.source_digest), so neither a changed config nor a
changed generator reads a stale pool.
"""
import functools
import glob
import hashlib
import json
import os

import grain
import jax
import numpy as np

from jaxplan.batch import FIELDS, Batch
from jaxplan.data.features import FeatureConfig
from jaxplan.data.shards import expected_shapes, load_arrays, load_checked
from jaxplan.data.synthetic import source_digest


class ShardSource:
  """Random-access source over a folder of `.npz` sample shards (grain RandomAccessDataSource).

  Shard lengths are read once; shards are decompressed lazily and kept in a small LRU cache, so
  memory stays bounded for large converted datasets.
  """

  def __init__(self, directory: str, cache_shards: int = 8, shapes: dict = None):
    self.directory = directory
    if not os.path.isdir(directory):
      raise FileNotFoundError(f'data directory {directory!r} does not exist (set input.train_dir '
                              f'/ input.val_dir to the output of python -m jaxplan.data.convert)')
    self.paths = sorted(glob.glob(os.path.join(directory, '*.npz')))
    if not self.paths:
      raise FileNotFoundError(f'data directory {directory!r} holds no .npz sample shards')
    # every shard is checked once when the source opens (CRCs, shapes, finite where valid), so a
    # bad file stops training before it starts, named, instead of mid-run or silently
    lengths = _checked_lengths(directory, self.paths, shapes)
    self.offsets = np.concatenate([[0], np.cumsum(lengths)])
    self._load = functools.lru_cache(maxsize=cache_shards)(self._read)

  def _read(self, i):
    return load_arrays(self.paths[i])

  def __len__(self):
    return int(self.offsets[-1])

  def __getitem__(self, index):
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f'{self.directory}: sample {index} out of range [0, {len(self)})')
    s = int(np.searchsorted(self.offsets, index, side='right')) - 1
    arrays = self._load(s)
    return {f: a[index - self.offsets[s]] for f, a in arrays.items()}

  def __repr__(self):
    return f'ShardSource({self.directory!r}, {len(self.paths)} shards, {len(self)} samples)'


def synthetic_pool(cfg, split: str, progress: bool = True) -> str:
  """Generates (once) and returns the folder of the synthetic `split` pool ('train' or 'val')."""
  from jaxplan.data import convert
  inp = cfg.input
  n, first = ((inp.train_scenes, inp.scene_seed) if split == 'train'
              else (inp.val_scenes, inp.val_seed))
  if n <= 0:
    raise ValueError(f'input.{split}_scenes must be > 0 for the synthetic source, got {n}')
  fcfg = FeatureConfig.from_config(cfg.data)
  mix = None
  if split == 'train' and inp.get('risk_share', 0.0) > 0:
    mix = dict(risk_share=float(inp.risk_share), risk_ps=tuple(float(p) for p in inp.risk_ps),
               risk_families=tuple(inp.risk_families))
  spec = {'features': repr(fcfg), 'first': first, 'n': n, 'synthetic': dict(cfg.data.synthetic),
          'source': source_digest()}
  if mix:                             # (no key without it: the default pools keep their folder)
    spec['risk'] = mix
  key = json.dumps(spec, sort_keys=True)
  out = os.path.join(inp.cache_dir, 'synthetic-' + hashlib.sha1(key.encode()).hexdigest()[:10],
                     split)
  if os.path.exists(os.path.join(out, 'summary.json')):
    return out
  seeds = list(range(first, first + n))
  chunk = max(1, -(-n // (4 * max(1, inp.workers))))
  items = [seeds[i:i + chunk] for i in range(0, n, chunk)]
  convert.run('synthetic', items, out, workers=inp.workers, skip_corrupt=False, fcfg=fcfg,
              progress=progress, synthetic=mix)
  return out


CHECKED = '.checked.json'   # per-directory record of shards already checked (name, size, mtime)


def _checked_lengths(directory, paths, shapes):
  """Sample counts of the shards, each checked by `load_checked` unless the directory's
  CHECKED record has it with the same size, mtime and shapes (a re-opened folder costs nothing;
  a changed file is checked again). The record is best effort: a read-only folder is checked
  every time."""
  record_path = os.path.join(directory, CHECKED)
  try:
    with open(record_path) as f:
      record = json.load(f)
  except (OSError, ValueError):
    record = {}
  want = repr(sorted(shapes.items())) if shapes else ''
  lengths, changed = [], False
  for p in paths:
    st = os.stat(p)
    key = os.path.basename(p)
    entry = record.get(key)
    if entry and entry[:3] == [st.st_size, st.st_mtime_ns, want]:
      lengths.append(entry[3])
      continue
    n = len(load_checked(p, shapes)['speed_limit'])
    record[key] = [st.st_size, st.st_mtime_ns, want, n]
    lengths.append(n)
    changed = True
  if changed:
    try:
      tmp = f'{record_path}.{os.getpid()}.partial'
      with open(tmp, 'w') as f:
        json.dump(record, f)
      os.replace(tmp, record_path)
    except OSError:
      pass
  return lengths


def _shapes(cfg):
  return expected_shapes(FeatureConfig.from_config(cfg.data))


def make_source(cfg, split: str, progress: bool = True) -> ShardSource:
  """The random-access source of a split ('train' or 'val') as the config says."""
  inp = cfg.input
  if inp.source == 'synthetic':
    return ShardSource(synthetic_pool(cfg, split, progress), shapes=_shapes(cfg))
  if inp.source == 'shards':
    d = inp.train_dir if split == 'train' else inp.val_dir
    if not d:
      raise ValueError(f'input.source is "shards" but input.{split}_dir is empty')
    return ShardSource(d, shapes=_shapes(cfg))
  raise ValueError(f'input.source must be "synthetic" or "shards", got {inp.source!r}')


def stack(samples):
  """Stacks dict samples into dict batches (numpy [n, ...])."""
  return {f: np.stack([s[f] for s in samples]) for f in FIELDS}


def process_batch_size(global_batch: int) -> int:
  n = jax.process_count()
  if global_batch % n:
    raise ValueError(f'batch_size {global_batch} is not divisible by {n} processes')
  return global_batch // n


def train_iterator(source, cfg, process_index=None, process_count=None):
  """Infinite iterator of per-process training batches (dicts of numpy [b, ...]).

  Reshuffled every epoch from `input.shuffle_seed`; each process reads a disjoint slice of
  every epoch (process_index::process_count), so the global batch is the same for any number of
  processes. `get_state()` / `set_state()` give exact resume.
  """
  pi = jax.process_index() if process_index is None else process_index
  pc = jax.process_count() if process_count is None else process_count
  b = cfg.batch_size // pc
  if len(source) < cfg.batch_size:
    raise ValueError(f'{source}: {len(source)} samples, fewer than batch_size {cfg.batch_size}')
  ds = grain.MapDataset.source(source).shuffle(seed=cfg.input.shuffle_seed).repeat(None)
  # Global batches of consecutive shuffled samples; process pi takes its contiguous part.
  ds = ds.batch(cfg.batch_size, batch_fn=lambda xs: stack(xs[pi * b:(pi + 1) * b]))
  read = grain.ReadOptions(num_threads=cfg.input.read_threads,
                           prefetch_buffer_size=cfg.input.prefetch_batches)
  return iter(ds.to_iter_dataset(read))


def batches_per_step(cfg, stage: str) -> int:
  """How many pipeline batches (`train_iterator`) one training step of `stage` ('pretrain' or
  'joint') takes: 1, or train.joint_batch_size / batch_size for a joint step."""
  jb = cfg.train.get('joint_batch_size', 0)
  return jb // cfg.batch_size if stage == 'joint' and jb else 1


def step_batches(cfg, step: int, pretrain_steps: int) -> range:
  """The 1-based numbers of the pipeline batches training step `step` (1-based) takes."""
  if step <= pretrain_steps:
    return range(step, step + 1)
  k = batches_per_step(cfg, 'joint')
  first = pretrain_steps + (step - pretrain_steps - 1) * k + 1
  return range(first, first + k)


def next_batch(it, cfg, stage: str) -> dict:
  """The next training batch of `stage` from `train_iterator` `it`: one pipeline batch, or the
  concatenation of `batches_per_step` consecutive ones (dict of numpy [k * b, ...])."""
  parts = [next(it) for _ in range(batches_per_step(cfg, stage))]
  return parts[0] if len(parts) == 1 else jax.tree.map(lambda *x: np.concatenate(x), *parts)


def batch_files(source, cfg, step: int, pretrain_steps: int = None) -> list:
  """The shard files (and sample positions in them) of the global batch of training step
  `step` (1-based) of `train_iterator` on `source`: the same shuffle, read as indices only.
  pretrain_steps: the run's (resolved) number of pre-training steps, where joint steps take
  several pipeline batches (`step_batches`; default: train.pretrain_steps).
  Returns sorted 'file: samples [i, ...]' strings (for error messages)."""
  if pretrain_steps is None:
    pretrain_steps = cfg.train.pretrain_steps
  order = grain.MapDataset.range(len(source)).shuffle(seed=cfg.input.shuffle_seed).repeat(None)
  batches = order.batch(cfg.batch_size)
  idx = np.concatenate([np.asarray(batches[i - 1])
                        for i in step_batches(cfg, step, pretrain_steps)])
  where = {}
  for i in idx:
    s = int(np.searchsorted(source.offsets, i, side='right')) - 1
    where.setdefault(source.paths[s], []).append(int(i - source.offsets[s]))
  return [f'{p}: samples {sorted(v)}' for p, v in sorted(where.items())]


def eval_batches(source, batch_size: int, max_batches: int = -1):
  """Ordered batches of a split (the last one padded by repetition) with a validity mask.

  Yields (dict of numpy [batch_size, ...], valid [batch_size] bool).
  """
  n = len(source)
  nb = -(-n // batch_size)
  if max_batches > 0:
    nb = min(nb, max_batches)
  for i in range(nb):
    idx = np.arange(i * batch_size, (i + 1) * batch_size)
    valid = idx < n
    yield stack([source[int(j)] for j in np.where(valid, idx, n - 1)]), valid


def to_batch(arrays) -> Batch:
  return Batch(**arrays)
