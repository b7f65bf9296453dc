"""Training-step speed of configs/synthetic.py against earlier commits, on this machine, in one
run: the jitted pre-training and joint steps (forward, backward, optax update) at one batch
size (--batch, 16: configs/synthetic.py's since 2026-12-22, later), with the graph encoder and
the relative-pose encoder.

Timings on these shared 2-core VMs move by 20-30 % between calls and by 2-4x between machines,
so a change is read as a ratio to the earlier commit re-measured now (as bench/planner_compare.py
does for the planner): each revision runs in its own git worktree and process, on the same
synthetic windows (a small cached split in a temporary folder, made once by this tree), with
this tree's XLA flags; the rounds alternate between revisions; the table gives the median over
rounds of the median per call.

Run: python bench/train_compare.py [--revs ba1a0fe] [--rounds 2] -> bench/results/train_compare.md
"""
import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import (ROOT, RevisionTrees, header, run_in_tree, table,  # noqa: E402
                          write)  # (applies jaxplan.xla_env)

# Timed in the revision's own tree (its configs/synthetic.py, model and train step); argv:
# encoder, cache folder, repeats, batch size.
CHILD = r'''
import json, os, sys
sys.path.insert(0, os.getcwd())
import jax, jax.numpy as jnp
from bench.common import time_jitted
from configs import synthetic
from jaxplan.data import pipeline
from jaxplan.model import PlanningModel
from jaxplan.train import state as state_lib
from jaxplan.train.step import make_train_step

def main():
  encoder, cache, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
  cfg = synthetic.get_config('full')
  cfg.batch_size = int(sys.argv[4])
  cfg.predictor.encoder = encoder
  cfg.input.cache_dir, cfg.input.train_scenes, cfg.input.workers = cache, 12, 1
  src = pipeline.make_source(cfg, 'train')
  arrays = pipeline.stack([src[i % len(src)] for i in range(cfg.batch_size)])
  batch = jax.tree.map(jnp.asarray, pipeline.to_batch(arrays))
  model, params = PlanningModel.create(cfg, batch, jax.random.key(0))
  tx = state_lib.make_optimizer(cfg.train, 1000)
  st = state_lib.create(params, tx, 0)
  out = {}
  for stage in ('pretrain', 'joint'):
    step = make_train_step(model, tx, stage, dict(cfg.train.loss_weights), cfg.train.cost_scale)
    c, med, _ = time_jitted(step, st, batch, repeats=repeats, min_time=3.0)
    out[stage] = (med * 1e3, c)
  print('RESULT ' + json.dumps(out))

if __name__ == '__main__':
  main()
'''

ENCODERS = ('graph', 'graph_relative')
STAGES = ('pretrain', 'joint')


def _rounds(trees, args, cache):
  runs = [(rev, path) for rev, path in trees.items()] + [('this tree', ROOT)]
  times = {(lab, e, s): [] for lab, _ in runs for e in ENCODERS for s in STAGES}
  for r in range(args.rounds):
    for enc in ENCODERS:
      for label, tree in runs:
        res = run_in_tree(tree, CHILD, enc, cache, str(args.repeats), str(args.batch))
        for s in STAGES:
          times[label, enc, s].append(res[s][0])
        print(f'round {r + 1}: {label}, {enc}: '
              + ', '.join(f'{s} {res[s][0]:.0f} ms' for s in STAGES), flush=True)
  return times, runs


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--revs', nargs='*', default=['ba1a0fe'],
                  help='earlier commits to compare with (default: before the GAT rewrite)')
  ap.add_argument('--rounds', type=int, default=2)
  ap.add_argument('--repeats', type=int, default=20)
  ap.add_argument('--batch', type=int, default=16, help='batch size of every revision')
  ap.add_argument('--out', default='bench/results/train_compare.md')
  args = ap.parse_args()
  cache = tempfile.mkdtemp(prefix='train_compare_cache_')
  with RevisionTrees(args.revs, 'train_compare_') as trees:
    times, runs = _rounds(trees, args, cache)
  med = {k: statistics.median(v) for k, v in times.items()}
  base = args.revs[0]
  rows = []
  for enc in ENCODERS:
    for label, _ in runs:
      rows.append([enc, label] + [f'{med[label, enc, s]:.0f} ({med[label, enc, s] / med[base, enc, s]:.2f}x)'
                                  for s in STAGES])
  text = header('Training-step speed against earlier commits (same machine, same run)')
  text += (f'configs/synthetic.py (64 wide, batch {args.batch}, M = 1 in the joint step), each '
           f'revision in its own process and worktree on the same windows; median over '
           f'{args.rounds} alternating rounds of the median of >= {args.repeats} calls. ms per '
           f'step, and the ratio to `{base}`.\n\n')
  text += table(['encoder', 'revision'] + [f'{s} ms / step' for s in STAGES], rows)
  write(args.out, text)


if __name__ == '__main__':
  main()
