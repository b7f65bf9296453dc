"""Offline conversion: WOMD / AV2 / synthetic scenarios -> windowed sample shards.

  python -m jaxplan.data.convert --source womd --input 'DIR/*.tfrecord*' --out OUT --workers 2
  python -m jaxplan.data.convert --source av2 --input 'AV2/train/*' --out OUT
  python -m jaxplan.data.convert --source synthetic --num 1000 --seed 0 --out OUT

One shard per input file (per scenario directory for AV2, per 50 seeds for synthetic) named
after it, written atomically, so a re-run skips finished inputs (resume). Windows: H past and T
future steps at a stride (FeatureConfig's defaults = configs/default.py: data), e.g. 7 s windows
every 1 s. Every finished input leaves a record in OUT/.records/ (its counts and skip reasons,
also for an input that gave no samples, e.g. an empty file); OUT/summary.json sums the records
of every input ever converted into OUT, so a resumed or repeated run reports the whole folder.
An input that changed since its record (size or mtime) is converted again.
"""
import argparse
import glob
import json
import multiprocessing as mp
import os
import signal
import sys
import time

from tqdm import tqdm

from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.shards import write_shard


RECORDS = '.records'


class ConvertError(RuntimeError):
  """A conversion that cannot start or go on (e.g. an unwritable output folder)."""


def _scenes(source, item, skip_corrupt, summary, synthetic=None):
  if source != 'synthetic' and os.path.isfile(item) and os.path.getsize(item) == 0:
    summary['skipped'].append(f'{item}: empty file (0 bytes)')
    return
  if source == 'womd':
    from jaxplan.data.tfrecord import TFRecordReader
    from jaxplan.data.womd import WomdFormatError, parse_scenario
    reader = TFRecordReader(item, skip_corrupt=skip_corrupt)
    for i, data in enumerate(reader):
      try:
        yield parse_scenario(data, source=f'{item}: record {i}')
      except WomdFormatError as e:
        if not skip_corrupt:
          raise
        summary['skipped'].append(str(e))
    summary['skipped'].extend(reader.reasons)
  elif source == 'av2':
    from jaxplan.data.av2 import load_av2
    yield load_av2(item)
  else:
    from jaxplan.data.synthetic import pool_scene
    for seed in item:
      yield pool_scene(seed, **(synthetic or {}))


def _shard_name(source, item):
  if source == 'synthetic':
    return f'synthetic_{item[0]:07d}_{item[-1]:07d}.npz'
  return os.path.basename(os.path.normpath(item)) + '.npz'


def _stamp(source, item):
  """What identifies an input's version: size and mtime of a file or folder (none: synthetic)."""
  if source == 'synthetic':
    return None
  st = os.stat(item)
  return [st.st_size, st.st_mtime_ns]


def _record_path(out, source, item):
  return os.path.join(out, RECORDS, _shard_name(source, item) + '.json')


def _read_record(path):
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None           # missing or cut off by an interrupt: convert the input again


def _write_json(path, obj):
  tmp = f'{path}.{os.getpid()}.partial'          # per process: several may fill one cache
  with open(tmp, 'w') as f:
    json.dump(obj, f, indent=1)
  os.replace(tmp, path)


def convert_one(args):
  """Converts one input item into one shard (none if it gave no samples) and writes its record;
  returns the record (dict: item, scenes, samples, skipped, resumed). args: (source, item, out,
  fcfg, skip_corrupt, synthetic), synthetic the `synthetic.pool_scene` options or None."""
  source, item, out, fcfg, skip_corrupt, synthetic = args
  path = os.path.join(out, _shard_name(source, item))
  rec_path = _record_path(out, source, item)
  stamp = _stamp(source, item)
  old = _read_record(rec_path)
  if old is not None and old.get('stamp') == stamp and (old['samples'] == 0
                                                        or os.path.exists(path)):
    return dict(old, resumed=True)
  summary = {'item': str(item), 'stamp': stamp, 'scenes': 0, 'samples': 0, 'skipped': [],
             'resumed': False}
  samples = []
  try:
    for scene in _scenes(source, item, skip_corrupt, summary, synthetic):
      try:
        s = make_samples(scene, fcfg)
      except ValueError as e:              # e.g. an EV log that matches no lane
        if not skip_corrupt:
          raise
        summary['skipped'].append(f'{item}: {scene.scenario_id}: {e}')
        continue
      summary['scenes'] += 1
      summary['samples'] += len(s)
      samples.extend(s)
  except ValueError as e:
    if not skip_corrupt:
      raise
    summary['skipped'].append(str(e))
  if summary['scenes'] == 0 and not summary['skipped']:
    summary['skipped'].append(f'{item}: no scenarios in this input')
  if samples:
    write_shard(path, samples)
  elif os.path.exists(path):
    os.remove(path)                     # an input that changed and now gives nothing
  _write_json(rec_path, summary)        # after the shard: a record always means "done"
  return summary


def _check_writable(out):
  """Creates `out` and proves it writable before any input is parsed (ConvertError if not)."""
  try:
    os.makedirs(os.path.join(out, RECORDS), exist_ok=True)
    probe = os.path.join(out, RECORDS, f'.probe-{os.getpid()}')
    with open(probe, 'w') as f:
      f.write('ok')
    os.remove(probe)
  except OSError as e:
    raise ConvertError(f'cannot write to the output folder {out!r}: {e.strerror or e}') from None


def folder_summary(out, source=None) -> dict:
  """Sums the records of every input converted into `out` (what OUT/summary.json holds)."""
  recs = []
  d = os.path.join(out, RECORDS)
  for name in sorted(os.listdir(d)) if os.path.isdir(d) else []:
    if name.endswith('.json'):
      r = _read_record(os.path.join(d, name))
      if r is not None:
        recs.append(r)
  return {'source': source, 'inputs': len(recs),
          'scenes': sum(r['scenes'] for r in recs),
          'samples': sum(r['samples'] for r in recs),
          'skipped': [s for r in recs for s in r['skipped']]}


def _raise_exit(signum, frame):
  raise SystemExit(128 + signum)        # unwinds through the pool's with: workers terminated


def run(source, items, out, workers=1, skip_corrupt=True, fcfg=None, progress=True,
        synthetic=None):
  """Converts all items; returns the folder's summary (see `folder_summary`) with this run's
  counts under 'run' (inputs, converted, resumed, scenes and samples converted now).
  synthetic: options of `synthetic.pool_scene` (the risk-family mixture) for the synthetic
  source; None: the default scenes."""
  _check_writable(out)
  fcfg = fcfg or FeatureConfig()        # its defaults are configs/default.py's data section
  jobs = [(source, it, out, fcfg, skip_corrupt, synthetic) for it in items]
  results = []
  bar = tqdm(total=len(jobs), desc=f'convert {source}', unit='file', disable=not progress)
  if workers <= 1:
    for j in jobs:
      results.append(convert_one(j))
      bar.update()
  else:
    # SIGTERM ends the parent through SystemExit, so the pool's exit terminates the workers
    # (otherwise they would run on, writing shards, after the parent is gone)
    previous = signal.signal(signal.SIGTERM, _raise_exit)
    try:
      with mp.get_context('spawn').Pool(workers) as pool:
        for r in pool.imap_unordered(convert_one, jobs):
          results.append(r)
          bar.update()
    finally:
      signal.signal(signal.SIGTERM, previous)
  bar.close()
  new = [r for r in results if not r['resumed']]
  total = folder_summary(out, source)
  total['run'] = {'inputs': len(items), 'converted': len(new), 'resumed': len(results) - len(new),
                  'scenes': sum(r['scenes'] for r in new), 'samples': sum(r['samples'] for r in new)}
  _write_json(os.path.join(out, 'summary.json'), total)
  return total


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--source', choices=('womd', 'av2', 'synthetic'), required=True)
  ap.add_argument('--input', help='glob of files (womd) or scenario directories (av2)')
  ap.add_argument('--num', type=int, default=100, help='synthetic: number of scenes')
  ap.add_argument('--seed', type=int, default=0, help='synthetic: first seed')
  ap.add_argument('--out', required=True)
  ap.add_argument('--workers', type=int, default=1)
  ap.add_argument('--strict', action='store_true', help='stop at the first bad record')
  args = ap.parse_args(argv)
  if args.source == 'synthetic':
    seeds = list(range(args.seed, args.seed + args.num))
    items = [seeds[i:i + 50] for i in range(0, len(seeds), 50)]
  else:
    if not args.input:
      ap.error('--input is required for womd and av2')
    items = sorted(glob.glob(args.input))
    if args.source == 'av2':
      items = [d for d in items if os.path.isdir(d)]
    if not items:
      ap.error(f'--input {args.input!r} matches no {"directory" if args.source == "av2" else "file"}')
  if args.source == 'synthetic' and (args.num < 1 or args.seed < 0):
    ap.error(f'--num must be >= 1 and --seed >= 0 (got {args.num}, {args.seed})')
  t0 = time.perf_counter()
  try:
    total = run(args.source, items, args.out, args.workers, skip_corrupt=not args.strict)
  except ConvertError as e:
    print(f'error: {e}', file=sys.stderr)
    raise SystemExit(2) from None
  dt = time.perf_counter() - t0
  r = total['run']
  print(f"{r['inputs']} inputs: {r['converted']} converted ({r['scenes']} scenes, {r['samples']} "
        f"samples) in {dt:.1f} s, {r['resumed']} already done; {args.out} holds "
        f"{total['inputs']} inputs, {total['scenes']} scenes, {total['samples']} samples, "
        f"skipped {len(total['skipped'])}")
  for s in total['skipped'][:10]:
    print('  skipped:', s)
  return total


if __name__ == '__main__':
  main()
