"""Offline conversion: WOMD / AV2 / synthetic scenarios -> windowed sample shards.

  python -m jaxplan.data.convert --source womd --input 'DIR/*.tfrecord*' --out OUT --workers 2
  python -m jaxplan.data.convert --source av2 --input 'AV2/train/*' --out OUT
  python -m jaxplan.data.convert --source synthetic --num 1000 --seed 0 --out OUT

One shard per input file (per scenario directory for AV2, per 50 seeds for synthetic) named
after it, written atomically, so a re-run skips finished shards (resume). Windows: H past and T
future steps at a stride (FeatureConfig's defaults = configs/default.py: data), e.g. 7 s windows every 1 s. Prints and writes
OUT/summary.json: scenes, samples, skipped records and scenes with their reasons.
"""
import argparse
import glob
import json
import multiprocessing as mp
import os
import time

from tqdm import tqdm

from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.shards import write_shard


def _scenes(source, item, skip_corrupt, summary):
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
    from jaxplan.data.synthetic import generate_scene
    for seed in item:
      yield generate_scene(seed)


def _shard_name(source, item):
  if source == 'synthetic':
    return f'synthetic_{item[0]:07d}_{item[-1]:07d}.npz'
  return os.path.basename(os.path.normpath(item)) + '.npz'


def convert_one(args):
  """Converts one input item into one shard; returns its summary dict."""
  source, item, out, fcfg, skip_corrupt = args
  path = os.path.join(out, _shard_name(source, item))
  summary = {'item': str(item), 'scenes': 0, 'samples': 0, 'skipped': [], 'resumed': False}
  if os.path.exists(path):
    summary['resumed'] = True
    return summary
  samples = []
  try:
    for scene in _scenes(source, item, skip_corrupt, summary):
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
  if samples:
    write_shard(path, samples)
  return summary


def run(source, items, out, workers=1, skip_corrupt=True, fcfg=None, progress=True):
  """Converts all items; returns the combined summary."""
  os.makedirs(out, exist_ok=True)
  fcfg = fcfg or FeatureConfig()        # its defaults are configs/default.py's data section
  jobs = [(source, it, out, fcfg, skip_corrupt) for it in items]
  results = []
  bar = tqdm(total=len(jobs), desc=f'convert {source}', unit='file', disable=not progress)
  if workers <= 1:
    for j in jobs:
      results.append(convert_one(j))
      bar.update()
  else:
    with mp.get_context('spawn').Pool(workers) as pool:
      for r in pool.imap_unordered(convert_one, jobs):
        results.append(r)
        bar.update()
  bar.close()
  total = {'source': source, 'inputs': len(items),
           'resumed': sum(r['resumed'] for r in results),
           'scenes': sum(r['scenes'] for r in results),
           'samples': sum(r['samples'] for r in results),
           'skipped': [s for r in results for s in r['skipped']]}
  with open(os.path.join(out, 'summary.json'), 'w') as f:
    json.dump(total, f, indent=1)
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
  t0 = time.perf_counter()
  total = run(args.source, items, args.out, args.workers, skip_corrupt=not args.strict)
  dt = time.perf_counter() - t0
  print(f"{total['inputs']} inputs ({total['resumed']} already done), {total['scenes']} scenes, "
        f"{total['samples']} samples in {dt:.1f} s; skipped {len(total['skipped'])}")
  for s in total['skipped'][:10]:
    print('  skipped:', s)
  return total


if __name__ == '__main__':
  main()
