"""Conversion speed: WOMD and AV2 scenes/s and samples/s with 1 and 2 workers.

The real samples (../shared/data/real) are replicated: WOMD's one Scenario into files of 25
records each, AV2's one scenario directory into copies. Run by hand:
  python bench/convert.py [--womd_records 200] [--av2_copies 40]   -> bench/results/convert.md
"""
import argparse
import glob
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import header, table, write  # noqa: E402
from jaxplan.data.convert import run  # noqa: E402
from jaxplan.data.tfrecord import read_records, write_records  # noqa: E402

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', 'shared', 'data', 'real')
DIPP_SCENES, DIPP_SECONDS = 10_000, 3 * 86_400     # "~10k scenarios in several days" (3 assumed)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--womd_records', type=int, default=200)
  ap.add_argument('--av2_copies', type=int, default=40)
  ap.add_argument('--out', default='bench/results/convert.md')
  args = ap.parse_args()
  tmp = tempfile.mkdtemp()
  rec = read_records(os.path.join(REAL, 'waymo', 'motion_data_one_scenario.tfrecord'))[0]
  per_file = 25
  for i in range(args.womd_records // per_file):
    write_records(os.path.join(tmp, f'womd-{i:04d}.tfrecord'), [rec] * per_file)
  src = glob.glob(os.path.join(REAL, 'av2', '*', ''))[0]
  for i in range(args.av2_copies):
    shutil.copytree(src, os.path.join(tmp, 'av2', f'{i:04d}'))
  rows = []
  for source, items in (('womd', sorted(glob.glob(os.path.join(tmp, 'womd-*.tfrecord')))),
                        ('av2', sorted(glob.glob(os.path.join(tmp, 'av2', '*'))))):
    for workers in (1, 2):
      out = os.path.join(tmp, f'out-{source}-{workers}')
      t0 = time.perf_counter()
      total = run(source, items, out, workers=workers, progress=False)
      dt = time.perf_counter() - t0
      sps = total['scenes'] / dt
      rows.append((source, workers, total['scenes'], total['samples'], f'{dt:.1f}',
                   f'{sps:.1f}', f'{total["samples"] / dt:.1f}',
                   f'{sps / (DIPP_SCENES / DIPP_SECONDS):,.0f}x'))
      print(rows[-1], flush=True)
  shutil.rmtree(tmp)
  text = header('Conversion benchmark (Scene -> windowed sample shards)')
  text += (f'WOMD: the real Scenario (83 tracks, 301 map features, 91 steps -> 3 windows) replicated '
           f'to {args.womd_records} records in files of {per_file}; AV2: the real scenario '
           f'(58 tracks, 71 lanes, 110 steps -> 5 windows) copied {args.av2_copies} times. Wall time '
           f'includes process start-up (spawn) and compressed shard writing. The last column '
           f'compares with DIPP\'s converter, reported at ~10k WOMD scenarios in "many days" '
           f'(issue #39); "several days" is taken as 3 days (0.039 scenes/s): an optimistic '
           f'reading for DIPP, so the ratio is a lower bound.\n\n')
  text += table(('source', 'workers', 'scenes', 'samples', 'seconds', 'scenes/s', 'samples/s',
                 'vs DIPP'), rows)
  write(args.out, text)


if __name__ == '__main__':
  main()
