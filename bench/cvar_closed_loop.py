"""The risk suite in closed loop: the true distribution of the future (the J re-draws of each
risk scene, conditioned on what has been observed at every re-plan: `jaxplan.eval.
true_closed_loop`) and, with a trained model, ours (M samples, CVaR) against DIPP-style (the
medoid sample), every episode of a family advancing together (one batched planner call per
simulated 0.1 s):

  python bench/cvar_closed_loop.py [--trained runs/synthetic] [--config configs/synthetic.py]
      [--families crossing,lead_brake,pedestrian,cut_in] [--p 0.3] [--episodes 100]
      [--horizon 5] [--true_rows cvar,one,medoid,oracle] [--draws 20]
      [--methods ours,dipp] -> bench/results/cvar_closed_loop.md

Each family's scenes are `jaxplan.data.risk` logs from seed 2,000,000 (held out), the
dangerous mode drawn with probability p; the tables are evaluate.py's Table IV (mean ± 95 %
interval over episodes); differences are paired per episode. The true-distribution rows run
with log replay only (the draws are futures of agents that ignore the simulated EV), from zero
initial controls, with the trained model's cost weights (the config's constant ones without
--trained); the learned rows (--methods, needs --trained) with log replay and reactive agents.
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
from jaxplan.data.features import FeatureConfig  # noqa: E402
from jaxplan.eval import closed_loop as cl, open_loop as ol, true_closed_loop as tcl  # noqa: E402
from jaxplan.eval.run import closed_loop_runs, closed_loop_scenes  # noqa: E402
from jaxplan.model import SolverSettings, constant_weights  # noqa: E402
from jaxplan.planner import PlannerConfig  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402


TRUE_LABELS = {'cvar': 'true cvar', 'one': 'true one draw', 'medoid': 'true medoid',
               'oracle': 'oracle (the log)'}


def _draws(family, seeds, p, num_draws, kw):
  """Per scene seed, its num_draws re-draws of the future (future_seed 0..J-1; the past bit for
  bit that of the log, `closed_loop_scenes`)."""
  from tqdm import tqdm
  return [[risk.generate_risk_scene(family, s, p, future_seed=j, **kw) for j in range(num_draws)]
          for s in tqdm(seeds, desc=f'{family}: {num_draws} draws per scene')]


def episodes_for(d, half_width=0.02) -> str:
  """The episodes a paired difference d [n] (of 0/1 outcomes) needs for its 95 % interval to be
  narrower than +-half_width, at its observed variance (1.96^2 var / half_width^2); '–' where
  no pair differs."""
  var = float(np.var(d, ddof=1)) if len(d) > 1 else 0.0
  return str(int(np.ceil(1.96 ** 2 * var / half_width ** 2))) if var > 0 else '–'


def _paired(eps_a, eps_b):
  """Cells of a - b paired per episode: collision pp, the episodes a +-2 pp collision interval
  needs, drove into pp, progress m, jerk m/s^3."""
  cells = []
  for k in ('collision', 'collision_ahead', 'progress', 'jerk'):
    d = np.array([a[k] - b[k] for a, b in zip(eps_a, eps_b)], float)
    d = d[np.isfinite(d)]
    m, h = _ci(d)
    cells.append(f'{100 * m:+.1f} ± {100 * h:.1f}' if k.startswith('collision')
                 else f'{m:+.2f} ± {h:.2f}')
    if k == 'collision':
      cells.append(episodes_for(d))
  return cells


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--trained', default=None, help='a train.py workdir (the learned rows and '
                  'the cost weights of every row)')
  ap.add_argument('--config', default='configs/synthetic.py')
  ap.add_argument('--families', default=','.join(risk.FAMILIES))
  ap.add_argument('--p', type=float, default=0.3)
  ap.add_argument('--episodes', type=int, default=100)
  ap.add_argument('--horizon', type=float, default=5.0)
  ap.add_argument('--true_rows', default=','.join(tcl.KINDS),
                  help=f'true-distribution rows, a subset of {",".join(tcl.KINDS)} ("" for none)')
  ap.add_argument('--draws', type=int, default=20, help='J: re-draws per scene (at most M of '
                  'those consistent with what was observed given to the planner)')
  ap.add_argument('--tolerance', type=float, default=0.5,
                  help='m: a re-draw is kept while its agents stay this close to the observed')
  ap.add_argument('--num_samples', type=int, default=None,
                  help='M given to the planner (default: the config\'s eval.num_samples)')
  ap.add_argument('--methods', default='ours,dipp', help='the trained model\'s rows ("" for '
                  'none)')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'cvar_closed_loop.md'))
  args = ap.parse_args(argv)
  config = load_config(args.config)
  methods = tuple(m for m in args.methods.split(',') if m)
  kinds = tuple(k for k in args.true_rows.split(',') if k)
  for k in kinds:
    if k not in tcl.KINDS:
      ap.error(f'--true_rows: unknown row {k!r}; known: {",".join(tcl.KINDS)}')
  if methods and not args.trained:
    ap.error('--methods needs --trained (or --methods "" for the true-distribution rows alone)')
  c = config.eval.closed_loop
  c.source, c.num_scenes, c.horizon, c.gifs = 'risk', args.episodes, args.horizon, 0
  c.ablations = c.reactive = methods
  import jax
  key = jax.random.key(config.seed + 7)
  if args.trained:
    model, params, step = load_trained(config, args.trained,
                                       pipeline.make_source(config, 'train', progress=False))
    weights, pcfg, settings = model.weights(params), model.planner, model.test
    what = (f'Trained run `{args.trained}` (config `{args.config}`, checkpoint step {step}): '
            'its cost weights for every row')
  else:
    weights = {k: jax.numpy.float32(v) for k, v in constant_weights(config)
               if k in config.planner.terms}
    pcfg = PlannerConfig.from_config(config.planner)
    settings = SolverSettings.from_config(config.planner.test)
    what = f'No trained run: the constant cost weights of `{args.config}`'
  M = args.num_samples or config.eval.num_samples
  work = os.path.join(os.path.dirname(os.path.abspath(args.out)), 'cvar_closed_loop')
  os.makedirs(work, exist_ok=True)
  fcfg = FeatureConfig.from_config(config.data)
  ccfg = cl.ClosedLoopConfig(horizon=args.horizon, off_route=c.off_route,
                             brake_decel=pcfg.max_accel)
  text = header('The risk suite in closed loop')
  text += (f'{what}; {args.episodes} episodes per family (risk scenes from seed {c.seed}, p = '
           f'{args.p:g}), {args.horizon:g} s, re-planning every 0.1 s. True-distribution rows '
           f'(log replay, zero initial controls): of J = {args.draws} re-draws per scene, '
           f'those whose agents have stayed within {args.tolerance:g} m of the observed ones '
           f'at every step since now, at most M = {M} (the posterior by rejection, '
           '`jaxplan.eval.true_closed_loop`); learned rows: fresh samples at every re-plan, '
           'the model\'s initial controls.\n')
  paired, true_paired = [], []
  t0 = time.time()
  for fam in args.families.split(','):
    c.risk.family, c.risk.p = fam, args.p
    out = os.path.join(work, f'{fam}_p{args.p:g}')
    os.makedirs(out, exist_ok=True)
    if kinds:
      scenes = closed_loop_scenes(config)
      kw = dict(config.data.synthetic)
      kw['duration'] = c.duration
      draws = _draws(fam, [c.seed + i for i in range(len(scenes))], args.p, args.draws, kw)
      eps = {}
      for kind in kinds:
        fn = tcl.plan_fn(draws, kind, M, fcfg, weights, pcfg, settings, args.tolerance)
        eps[kind] = cl.simulate(fn, scenes, fcfg, ccfg, progress=True)
        cl.save_episodes(os.path.join(out, f'true_{kind}.json'), eps[kind])
      text += (f'\n### {fam}, true distribution, log replay\n\n'
               + ol.table3({TRUE_LABELS[k]: cl.confidence(e) for k, e in eps.items()},
                           cl.TABLE4[:9]))
      for a, b in (('cvar', 'one'), ('cvar', 'oracle'), ('medoid', 'one')):
        if a in eps and b in eps:
          true_paired.append([fam, f'{TRUE_LABELS[a]} − {TRUE_LABELS[b]}']
                             + _paired(eps[a], eps[b]))
    if methods:
      parts, _, _, _ = closed_loop_runs(config, model, params, key, methods, out, progress=True)
      for kind, label in (('closed_loop', 'log replay'), ('closed_loop_idm', 'reactive agents')):
        text += f'\n### {fam}, learned, {label}\n\n' + ol.table3(parts[kind], cl.TABLE4[:9])
        if {'ours', 'dipp'} <= set(methods):
          e = {m: json.load(open(os.path.join(out, f'{kind}_{m}.json'))) for m in methods}
          paired.append([fam, label] + _paired(e['ours'], e['dipp']))
  cols = ['collision pp', 'episodes for ±2 pp', 'drove into pp', 'progress m', 'jerk m/s³']
  if true_paired:
    text += ('\n### True distribution: paired per episode (mean ± 95 % interval)\n\n'
             + table(['family', 'difference'] + cols, true_paired))
  if paired:
    text += ('\n### Learned: ours − dipp, paired per episode (mean ± 95 % interval)\n\n'
             + table(['family', 'agents'] + cols, paired))
  text += f'\nRun time {(time.time() - t0) / 60:.1f} min.\n'
  write(args.out, text)
  return text


if __name__ == '__main__':
  main()
