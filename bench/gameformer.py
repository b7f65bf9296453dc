"""ours against the GameFormer baseline from trained runs already on disk (one or more seeds):
the Table III / IV rows of both and ours − GameFormer paired per window and episode.

  python bench/gameformer.py --ours runs/ps0 --gameformer runs/gf0    # seed 0
  python bench/gameformer.py --ours runs/r/seed0,runs/r/seed1 --gameformer runs/g0,runs/g1

Each run must have been evaluated (`evaluate.py`; ours with ours / dipp, GameFormer with
configs/gameformer.py's rows) on the same held-out split. The results command,
`python bench/synthetic.py`, trains and evaluates both itself on every seed and prints the same
tables; this script is for runs trained separately. -> bench/results/gameformer.md
"""
import argparse
import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import header, write  # noqa: E402
from bench.synthetic import merge_gameformer_rows, paired_gameformer, table  # noqa: E402
from jaxplan.eval import closed_loop as cl, open_loop as ol  # noqa: E402


def load(wd):
  with open(os.path.join(wd, 'eval', 'results.json')) as f:
    return json.load(f)


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--ours', required=True, help='comma-separated evaluated runs of ours')
  ap.add_argument('--gameformer', required=True, help='the GameFormer runs, seed for seed')
  ap.add_argument('--out', default='bench/results/gameformer.md')
  ap.add_argument('--note', default='', help='a paragraph on where the runs came from')
  args = ap.parse_args()
  ours, gfs = args.ours.split(','), args.gameformer.split(',')
  if len(ours) != len(gfs):
    raise SystemExit('--ours and --gameformer need one run each per seed')
  seeds = list(range(len(ours)))
  results = {}
  with tempfile.TemporaryDirectory() as tmp:
    for s, (a, g) in enumerate(zip(ours, gfs)):
      os.symlink(os.path.abspath(a), os.path.join(tmp, f'seed{s}'))
      os.makedirs(os.path.join(tmp, 'gameformer'), exist_ok=True)
      os.symlink(os.path.abspath(g), os.path.join(tmp, 'gameformer', f'seed{s}'))
      results[s] = merge_gameformer_rows(load(a), load(g))
    paired = paired_gameformer(tmp, seeds)
  names = ('ours', 'dipp', 'gameformer', 'gameformer_modes', 'il', 'gameformer_il')
  text = header('ours vs the GameFormer baseline')
  text += (f'Runs: ours {ours}, GameFormer {gfs}. ' + args.note + '\n\n')
  for title, mode, cols in (('Open loop (Table III)', 'open_loop', ol.TABLE3),
                            ('Closed loop, log replay (Table IV)', 'closed_loop', cl.TABLE4),
                            ('Closed loop, reactive agents (IDM)', 'closed_loop_idm',
                             cl.TABLE4)):
    if any(results[s].get(mode) for s in seeds):
      text += f'## {title}\n\n' + table(results, seeds, mode, cols, names)
  text += paired
  write(os.path.abspath(args.out), text)


if __name__ == '__main__':
  main()
