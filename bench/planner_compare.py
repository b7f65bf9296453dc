"""Planner speed of this tree against earlier commits, on this machine, in one run.

Timings on these shared 2-core VMs move by 2-4x between machines (the same commit measured
13.6 ms and 60 ms per plan on two Xeons called the same), so a target set on one machine is
checked here as a ratio to the commit it was set against, re-measured now. Each revision is
checked out into a temporary git worktree and timed in its own process with its own
`bench/planner.py` problems and settings (the same random problems in every revision) and the
same XLA flags (this tree's `jaxplan.xla_env`); the rounds alternate between revisions, and
the table gives the median over rounds.

Run: python bench/planner_compare.py [--revs 4981fbb] [--circles REV ...] [--rounds 2]
     -> bench/results/planner_compare.md
"""
import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import (ROOT, RevisionTrees, header, run_in_tree, table,  # noqa: E402
                          write)  # (applies jaxplan.xla_env)

# Timed in the revision's own tree (its bench/planner.py: problems, plan_fn, train_fwd_bwd, W);
# `safety` is passed only where the revision's PlannerConfig knows the field.
CHILD = r'''
import dataclasses, functools, json, os, sys
sys.path.insert(0, os.getcwd())
import jax, jax.numpy as jnp
from bench import planner as bp
from bench.common import time_jitted
from jaxplan.planner import PlannerConfig
safety = sys.argv[1]
fields = {f.name for f in dataclasses.fields(PlannerConfig)}
cfg = PlannerConfig(safety=safety) if 'safety' in fields else PlannerConfig()
w = {k: jnp.float32(v) for k, v in bp.W.items()}
out = {}
for b in (1, 32):
  p = bp.problems(b, 10)
  c, med, _ = time_jitted(bp.plan_fn(50, 0.2, 1e-2, cfg), p, w)
  out[f'test B={b}'] = (med * 1e3 / b, c)
p = bp.problems(32, 10)
fb = (functools.partial(bp.train_fwd_bwd, cfg=cfg)
      if 'cfg' in bp.train_fwd_bwd.__code__.co_varnames else bp.train_fwd_bwd)
c, med, _ = time_jitted(fb, p, w)
out['train fwd+bwd B=32'] = (med * 1e3 / 32, c)
print('RESULT ' + json.dumps(out))
'''

SETTINGS = ('test B=1', 'test B=32', 'train fwd+bwd B=32')


def _rounds(trees, args):
  # (label, tree, safety): earlier revisions run their default; this tree both gap models
  runs = [(rev, path, 'frenet') for rev, path in trees.items()]
  runs += [(f'{rev}, circles', trees[rev], 'circles') for rev in args.circles]
  runs += [('this tree, frenet', ROOT, 'frenet'), ('this tree, circles', ROOT, 'circles')]
  times = {label: {s: [] for s in SETTINGS} for label, _, _ in runs}
  compile_s = {label: {s: [] for s in SETTINGS} for label, _, _ in runs}
  for r in range(args.rounds):
    for label, tree, safety in runs:
      res = run_in_tree(tree, CHILD, safety)
      for s in SETTINGS:
        times[label][s].append(res[s][0])
        compile_s[label][s].append(res[s][1])
      print(f'round {r + 1}: {label}: ' + ', '.join(f'{s} {res[s][0]:.2f} ms' for s in SETTINGS),
            flush=True)
  return times, compile_s, runs


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--revs', nargs='*', default=['4981fbb'],
                  help='earlier commits to compare with (default: the planner issue\'s "today")')
  ap.add_argument('--circles', nargs='*', default=[],
                  help='of --revs, those also timed with the circles gap model (they must know it)')
  ap.add_argument('--rounds', type=int, default=2)
  ap.add_argument('--out', default='bench/results/planner_compare.md')
  args = ap.parse_args()
  with RevisionTrees(args.revs, 'planner_compare_') as trees:
    times, compile_s, runs = _rounds(trees, args)
  med = {lab: {s: statistics.median(v) for s, v in d.items()} for lab, d in times.items()}
  base = args.revs[0]
  rows = []
  for label, _, _ in runs:
    rows.append([label] + [f'{med[label][s]:.2f} ({med[label][s] / med[base][s]:.2f}x)'
                           for s in SETTINGS]
                + [f'{statistics.median(compile_s[label]["test B=32"]):.1f}'])
  text = header('Planner speed against earlier commits (same machine, same run)')
  text += (f'Each revision timed in its own process and worktree with its own `bench/planner.py` '
           f'problems (N=10 agents, M=10 samples, T=50), float32, jitted; median over '
           f'{args.rounds} alternating rounds of the median per call. ms per plan, and the ratio '
           f'to `{base}`. Test setting: 50 GN iterations, step 0.2, tol 1e-2; train: forward + '
           f'backward through 2 iterations (grads w.r.t. initial controls, samples, weights). '
           f'Earlier revisions plan with the frenet corridor unless labelled circles.\n\n')
  text += table(['revision'] + [f'{s} ms / plan' for s in SETTINGS] + ['compile s (test B=32)'],
                rows)
  text += ('\nThe planner issue (#14) set its targets on a machine where `4981fbb` measured '
           '13.6 ms (B=1), 10.4 ms (B=32) and 1.77 ms (train fwd+bwd): 8 / 4 / 1.5 ms, i.e. '
           '0.59x / 0.38x / 0.85x of that commit.\n')
  write(args.out, text)


if __name__ == '__main__':
  main()
