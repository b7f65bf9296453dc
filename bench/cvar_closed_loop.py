"""The risk suite in closed loop with a trained model: ours (M samples, CVaR) against DIPP-style
(the medoid sample), log replay and reactive agents, every episode of a family advancing
together (one batched model + planner call per simulated 0.1 s):

  python bench/cvar_closed_loop.py --trained runs/synthetic [--config configs/synthetic.py]
      [--families crossing,lead_brake,pedestrian,cut_in] [--p 0.3] [--episodes 100]
      [--horizon 5] -> bench/results/cvar_closed_loop.md

Each family's scenes are `jaxplan.data.risk` logs from seed 2,000,000 (held out), the
dangerous mode drawn with probability p; the tables are evaluate.py's Table IV (mean ± 95 %
interval over episodes), and ours − dipp is paired per episode.
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from bench.cvar import _ci  # noqa: E402
from jaxplan.cli import load_config  # noqa: E402
from jaxplan.data import pipeline, risk  # noqa: E402
from jaxplan.eval import closed_loop as cl, open_loop as ol  # noqa: E402
from jaxplan.eval.run import closed_loop_runs  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--trained', required=True, help='a train.py workdir')
  ap.add_argument('--config', default='configs/synthetic.py')
  ap.add_argument('--families', default=','.join(risk.FAMILIES))
  ap.add_argument('--p', type=float, default=0.3)
  ap.add_argument('--episodes', type=int, default=100)
  ap.add_argument('--horizon', type=float, default=5.0)
  ap.add_argument('--methods', default='ours,dipp')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'cvar_closed_loop.md'))
  args = ap.parse_args(argv)
  config = load_config(args.config)
  model, params, step = load_trained(config, args.trained,
                                     pipeline.make_source(config, 'train', progress=False))
  methods = tuple(args.methods.split(','))
  c = config.eval.closed_loop
  c.source, c.num_scenes, c.horizon, c.gifs = 'risk', args.episodes, args.horizon, 0
  c.ablations = c.reactive = methods
  work = os.path.join(os.path.dirname(args.out), 'cvar_closed_loop')
  os.makedirs(work, exist_ok=True)
  import jax
  key = jax.random.key(config.seed + 7)
  text = header('The risk suite in closed loop (trained predictor)')
  text += (f'Trained run `{args.trained}` (config `{args.config}`, checkpoint step {step}); '
           f'{args.episodes} episodes per family (risk scenes from seed {c.seed}, p = '
           f'{args.p:g}), {args.horizon:g} s, re-planning every 0.1 s with fresh samples.\n')
  paired = []
  t0 = time.time()
  for fam in args.families.split(','):
    c.risk.family, c.risk.p = fam, args.p
    out = os.path.join(work, f'{fam}_p{args.p:g}')
    os.makedirs(out, exist_ok=True)
    parts, _, _, _ = closed_loop_runs(config, model, params, key, methods, out, progress=True)
    for kind, label in (('closed_loop', 'log replay'), ('closed_loop_idm', 'reactive agents')):
      text += f'\n### {fam}, {label}\n\n' + ol.table3(parts[kind], cl.TABLE4[:7])
      if {'ours', 'dipp'} <= set(methods):
        eps = {m: json.load(open(os.path.join(out, f'{kind}_{m}.json'))) for m in methods}
        row = [fam, label]
        for k in ('collision', 'collision_ahead', 'progress'):
          d = np.array([a[k] - b[k] for a, b in zip(eps['ours'], eps['dipp'])], float)
          m, h = _ci(d)
          row.append(f'{100 * m:+.1f} ± {100 * h:.1f}' if k != 'progress'
                     else f'{m:+.1f} ± {h:.1f}')
        paired.append(row)
  if paired:
    text += ('\n### ours − dipp, paired per episode (mean ± 95 % interval)\n\n'
             + table(['family', 'agents', 'collision pp', 'drove into pp', 'progress m'],
                     paired))
  text += f'\nRun time {(time.time() - t0) / 60:.1f} min.\n'
  write(args.out, text)


if __name__ == '__main__':
  main()
