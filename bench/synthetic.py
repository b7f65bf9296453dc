"""The results run (issue #7): train configs/synthetic.py for several seeds, evaluate every
method open and closed loop on held-out synthetic scenes, answer the central question (does
planning against M samples with CVaR collide less than planning against one prediction?),
run the seed-0 model on the real WOMD / AV2 samples, and write bench/results/synthetic.md.

  python bench/synthetic.py                     # 3 seeds, about 2 h on 2 cores (+ the baselines)
  python bench/synthetic.py --size smoke --seeds 0,1 --workdir /tmp/r --out /tmp/r/r.md  # tests

Every number in the output file comes from this command. A run made by the same code and config
is reused: a finished one is skipped, an interrupted one resumes from its last checkpoint, so the
command can be run in pieces.
"""
import argparse
import csv
import json
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from bench.common import (across_seeds, checkpoint_step, code_version, config_hash, fmt,  # noqa: E402
                          header, logged_minutes, write)
from configs import gameformer, synthetic  # noqa: E402
from jaxplan.eval import closed_loop as cl, open_loop as ol  # noqa: E402
from jaxplan.eval.run import evaluate  # noqa: E402
from jaxplan.scene import VALID  # noqa: E402
from jaxplan.train.loop import train_and_evaluate  # noqa: E402

ALL = ('ours', 'dipp', 'il', 'il_prediction', 'ctrv', 'no_init', 'swap_weights', 'oracle', 'm5',
       'm10', 'm20', 'delta0.3', 'delta1.0')
SEEDED = ('ours', 'dipp')          # the ours-run methods evaluated on every seed
# table rows averaged over seeds: those, and the GameFormer run's rows (one run per seed)
ROWS_PER_SEED = SEEDED + ('gameformer', 'gameformer_modes', 'gameformer_il')
# rows of the GameFormer run (configs/gameformer.py): table row -> method in that run
GAMEFORMER_ROWS = {'gameformer': 'gameformer', 'gameformer_modes': 'gameformer_modes',
                   'gameformer_il': 'il'}
# Table rows: internal name -> what the row is
LABELS = {'ours': 'ours (M samples, CVaR)', 'dipp': 'DIPP-style (one prediction: the medoid)',
          'vanilla_il': 'Vanilla IL (EV-only network, no planner)',
          'il': 'IL + prediction (EV of a joint sample, no planner)',
          'il_prediction': 'IL + prediction, GT-closest sample (uses the log)',
          'ctrv': 'CTRV prediction + planner (ours\' initial controls)',
          'no_init': 'ours, zero initial controls',
          'fixed_weights': 'no learnable cost function (trained with constant weights)',
          'swap_weights': 'ours, constant weights swapped in at test time (not the paper\'s row)',
          'oracle': 'planner + logged future, ours\' initial controls (uses the log)',
          'm5': 'ours, M = 5', 'm10': 'ours, M = 10', 'm20': 'ours, M = 20',
          'delta0.3': 'ours, CVaR delta = 0.3', 'delta1.0': 'ours, CVaR delta = 1.0 (the mean)',
          'gameformer': 'GameFormer + planner (most likely joint mode)',
          'gameformer_modes': 'GameFormer + planner, all its modes under CVaR',
          'gameformer_il': 'GameFormer, EV of the most likely mode (no planner)'}
# Joint-stage recipes (config overrides). 'default': configs/synthetic.py as is (the paper's joint
# stage: L_pred on the single-step sample, planner gradients into the predictor through the EV's
# actions; the surrounding agents' planner gradient is off, see configs/default.py). 'diverse':
# the joint stage keeps the predictor on the DDPM loss alone and lets no planner gradient into
# it (the investigation of the null result).
RECIPES = {'default': {},
           'diverse': {'train.loss_weights.prediction': 0.0, 'train.planner_grad_to_ev': False}}
# What the numbers of this command are still known to get wrong (the planner, predictor and CVaR
# issues of this wave); each fix removes its line.
KNOWN_DEFECTS = (
    'the predictor is at 0.50x CTRV\'s minADE (1.31 vs 2.64 m, bench/results/predictor_quality.md, '
    '3 seeds), not the predictor issue\'s 0.4x, and its samples miss part of the true spread '
    '(coverage 0.71, precision 0.49 against re-drawn routes, not 0.8); the closed loop has 12 '
    'scenes per seed (intervals of 10-25 pp).',
)
REAL = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), '..',
                    'shared', 'data', 'real')


def seed_config(size, seed, recipe='default'):
  c = synthetic.get_config(size)
  c.seed = seed
  c.input.shuffle_seed = seed
  c.update_from_flattened_dict(RECIPES[recipe])
  if recipe != 'default':
    c.eval.closed_loop.reactive = ()
  return c


def fixed_weights_config(size, seed):
  """Table V's "no learnable cost function": the same run trained with constant weights."""
  c = seed_config(size, seed)
  c.train.learn_weights = False
  c.eval.closed_loop.reactive = ()
  return c


def merge_gameformer_rows(res, gameformer_res):
  """Adds a GameFormer run's rows (GAMEFORMER_ROWS) to ours' results of the same seed."""
  for mode in ('open_loop', 'closed_loop', 'closed_loop_idm'):
    for row, method in GAMEFORMER_ROWS.items():
      if method in gameformer_res.get(mode, {}):
        res.setdefault(mode, {})[row] = gameformer_res[mode][method]
  return res


def gameformer_config(size, seed):
  """The GameFormer baseline (configs/gameformer.py): same data, encoder, planner and steps."""
  c = gameformer.get_config(size)
  c.seed = seed
  c.input.shuffle_seed = seed
  return c


def vanilla_il_config(size, seed):
  """The EV-only imitation network (pre-training stage only, DDPM on the EV's future)."""
  c = seed_config(size, seed)
  c.train.ev_only = True
  c.train.num_steps = c.train.pretrain_steps
  c.eval.closed_loop.reactive = ()
  return c


def run_dir(workdir, recipe, seed):
  return os.path.join(workdir, f'seed{seed}' if recipe == 'default' else f'{recipe}/seed{seed}')


def read_csv(path):
  with open(path) as f:
    rows = list(csv.DictReader(f))
  return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}


def paired(a, b, mask=None):
  """Mean of a - b over paired samples with a 95% normal interval."""
  d = np.asarray(a, float) - np.asarray(b, float)
  if mask is not None:
    d = d[mask]
  n = d.size
  if n < 2:
    return float(d.mean()) if n else float('nan'), float('nan'), n
  return float(d.mean()), 1.96 * d.std(ddof=1) / np.sqrt(n), n


def provenance(cfg) -> dict:
  """What a cached run or evaluation was made by: the code version and the config's hash."""
  return {'code': code_version(), 'config': config_hash(cfg)}


def _load_json(path):
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def train_and_eval(cfg, wd, ablations, progress, closed_loop=True):
  """Trains one run and evaluates it, reusing a finished training or evaluation only when the
  same code version and config made it (`provenance`; recorded in wd/provenance.json and in the
  evaluation's results.json). A training interrupted under the same key resumes from its last
  checkpoint (the loop restores it exactly); a run made by other code is deleted and redone.
  Returns (results, training minutes): for a resumed run, the wall minutes of its last piece plus
  the logged-rate estimate of the steps before it (`bench.common.logged_minutes`)."""
  key = provenance(cfg)
  prov_path = os.path.join(wd, 'provenance.json')
  prov = _load_json(prov_path)
  made_by = prov and (prov.get('train') or prov.get('started'))
  if os.path.exists(wd) and (made_by != key or 'dirty' in key['code']):
    print(f'{wd}: made by {made_by}, not {key}: training again', flush=True)
    shutil.rmtree(wd)
    prov = None
  if prov is None or 'train' not in prov:
    start = checkpoint_step(wd)
    if start:
      print(f'{wd}: interrupted at step {start} by the same code and config: resuming', flush=True)
    os.makedirs(wd, exist_ok=True)
    with open(prov_path, 'w') as f:
      json.dump({'started': key}, f, indent=1)
    t0 = time.perf_counter()
    train_and_evaluate(cfg, wd, progress=progress)
    prov = {'train': key, 'train_min': (time.perf_counter() - t0) / 60}
    if start:
      prov['resumed_at'] = start
      prov['train_min'] += logged_minutes(wd, start)
    with open(prov_path, 'w') as f:
      json.dump(prov, f, indent=1)
  res = _reuse(wd, ablations, key)
  if res is None:
    res = evaluate(cfg, wd, ablations, closed_loop=closed_loop, progress=progress)
    path = os.path.join(wd, 'eval', 'results.json')
    saved = _load_json(path)
    saved['provenance'] = key
    with open(path, 'w') as f:
      json.dump(saved, f, indent=1)
  return res, prov['train_min']


def table(results, seeds, mode, cols, names):
  """Markdown rows: names in ROWS_PER_SEED with several seeds as mean ± t-interval of the seed means;
  others from the first seed with their 95% CI over samples."""
  text = '| Method | ' + ' | '.join(c[0] for c in cols) + ' | seeds |\n'
  text += '|---' * (len(cols) + 2) + '|\n'
  for name in names:
    base, first_only = name.split('@')[0], name.endswith('@first')
    per = [results[s][mode][base] for s in seeds if base in results[s].get(mode, {})]
    per = per[:1] if first_only else per
    if not per:
      continue
    cells = []
    for _, key, scale in cols:
      if base in ('vanilla_il', 'oracle') and key in ('min_ade', 'min_fde'):
        cells.append('–')                       # no predicted agents / the log itself
        continue
      if base in ROWS_PER_SEED and len(per) > 1:
        m, h, _ = across_seeds([p[key][0] for p in per if key in p])
      elif key in per[0]:
        m, h, _ = per[0][key]
      else:
        cells.append('–')
        continue
      cells.append(fmt(m, h, scale))
    label = LABELS.get(base, base) + (f' (seed {seeds[0]} only)' if first_only else '')
    text += f'| {label} | ' + ' | '.join(cells) + f' | {len(per)} |\n'
  return text + '\n'


# rows compared with ours in `paired_table`: (row, run folder under the seed-0 workdir or None,
# the method's CSV in that run's eval/)
PAIRED_ROWS = (('dipp', None, 'dipp'), ('ctrv', None, 'ctrv'), ('no_init', None, 'no_init'),
               ('fixed_weights', 'fixed_weights', 'ours'), ('swap_weights', None, 'swap_weights'),
               ('oracle', None, 'oracle'), ('m5', None, 'm5'), ('m20', None, 'm20'),
               ('delta0.3', None, 'delta0.3'), ('delta1.0', None, 'delta1.0'),
               ('il', None, 'il'), ('vanilla_il', 'vanilla_il', 'il'))


def paired_table(workdir, seed):
  """Every row minus ours on the same held-out windows (seed `seed`, recipe default): paired
  differences with 95% intervals, so "A beats B" can be read as significant or not."""
  ours = os.path.join(run_dir(workdir, 'default', seed), 'eval', 'open_loop_ours.csv')
  if not os.path.exists(ours):
    return ''
  a = read_csv(ours)
  cols = (('collision', 'collision pp', 100), ('collision_ahead', 'drove into pp', 100),
          ('plan_l2_5s', 'L2@5s m', 1), ('acc', 'acc m/s²', 1))
  text = (f'## Paired differences from ours (seed {seed}, same windows)\n\nRow minus ours per '
          'held-out window, mean ± 95% interval; an interval that contains 0 is no evidence of a '
          'difference.\n\n| row | ' + ' | '.join(c[1] for c in cols) + ' | n |\n'
          + '|---' * (len(cols) + 2) + '|\n')
  for row, folder, method in PAIRED_ROWS:
    wd = os.path.join(workdir, folder, f'seed{seed}') if folder else run_dir(workdir, 'default',
                                                                            seed)
    path = os.path.join(wd, 'eval', f'open_loop_{method}.csv')
    if not os.path.exists(path):
      continue
    b = read_csv(path)
    cells = []
    for key, _, scale in cols:
      ok = np.isfinite(a[key]) & np.isfinite(b[key])
      m, h, n = paired(b[key], a[key], ok)
      cells.append(fmt(m, h, scale))
    text += f'| {LABELS.get(row, row)} | ' + ' | '.join(cells) + f' | {n} |\n'
  return text + '\n'


def paired_gameformer(workdir, seeds):
  """ours minus the GameFormer rows (separately trained runs, the same held-out windows and
  closed-loop scenes), paired per window / episode and pooled over the seeds."""
  cols = (('collision', 'collision pp', 100), ('collision_ahead', 'drove into pp', 100),
          ('plan_l2_5s', 'L2@5s m', 1), ('min_ade', 'minADE m', 1), ('min_fde', 'minFDE m', 1))
  rows = []
  for row in ('gameformer', 'gameformer_modes'):
    a_all, b_all = {k: [] for k, _, _ in cols}, {k: [] for k, _, _ in cols}
    for s in seeds:
      pa = os.path.join(run_dir(workdir, 'default', s), 'eval', 'open_loop_ours.csv')
      pb = os.path.join(workdir, 'gameformer', f'seed{s}', 'eval', f'open_loop_{row}.csv')
      if not (os.path.exists(pa) and os.path.exists(pb)):
        continue
      a, b = read_csv(pa), read_csv(pb)
      if len(a['collision']) != len(b['collision']):
        raise ValueError(f'{pa} and {pb}: different windows ({len(a["collision"])} vs '
                         f'{len(b["collision"])})')
      for k, _, _ in cols:
        a_all[k].append(a[k])
        b_all[k].append(b[k])
    if not a_all['collision']:
      continue
    cells = []
    for k, _, scale in cols:
      a, b = np.concatenate(a_all[k]), np.concatenate(b_all[k])
      m, h, n = paired(a, b, np.isfinite(a) & np.isfinite(b))
      cells.append(fmt(m, h, scale))
    closed = []
    for kind, agents in (('closed_loop', 'log replay'), ('closed_loop_idm', 'reactive')):
      pairs = [(_eps_path(run_dir(workdir, 'default', s), kind, 'ours'),
                _eps_path(os.path.join(workdir, 'gameformer', f'seed{s}'), kind, row))
               for s in seeds]
      pairs = [p for p in pairs if all(os.path.exists(x) for x in p)]
      if pairs:
        ca = np.concatenate([[e['collision'] for e in _load_json(pa)] for pa, _ in pairs])
        cb = np.concatenate([[e['collision'] for e in _load_json(pb)] for _, pb in pairs])
        mm, hh, nn = paired(ca, cb)
        closed.append(f'{agents} {fmt(mm, hh, 100)} pp (n = {nn})')
    rows.append(f'| {LABELS[row]} | ' + ' | '.join(cells) + f' | {n} | '
                + ('; '.join(closed) or '–') + ' |\n')
  if not rows:
    return ''
  return ('## ours − GameFormer (paired, all seeds)\n\nours (diffusion predictor, M samples, '
          'CVaR) minus the GameFormer run of the same seed (configs/gameformer.py: same encoder, '
          'planner, data and steps) on the same held-out windows, pooled over the seeds; mean ± '
          '95% interval.\n\n| ours − | ' + ' | '.join(c[1] for c in cols)
          + ' | n | closed-loop collision |\n' + '|---' * (len(cols) + 3) + '|\n'
          + ''.join(rows) + '\n')


def central(workdir, recipe, seeds):
  """The central question for one recipe: paired ours − dipp collision differences (all
  collisions, and those where the EV drove into the agent)."""
  cols = {'collision': 'all collisions', 'collision_ahead': 'drove into an agent'}
  a_all, b_all, div_all, per_seed = {k: [] for k in cols}, {k: [] for k in cols}, [], []
  for s in seeds:
    d = os.path.join(run_dir(workdir, recipe, s), 'eval')
    a = read_csv(os.path.join(d, 'open_loop_ours.csv'))
    b = read_csv(os.path.join(d, 'open_loop_dipp.csv'))
    for k in cols:
      a_all[k].append(a[k])
      b_all[k].append(b[k])
    div_all.append(a['diversity'])
    per_seed.append(a['collision'].mean() - b['collision'].mean())
  a_all = {k: np.concatenate(v) for k, v in a_all.items()}
  b_all = {k: np.concatenate(v) for k, v in b_all.items()}
  div_all = np.concatenate(div_all)
  multi = div_all > 2.0
  text = (f'Recipe `{recipe}`: open-loop collision rate, ours minus dipp (same model, same M '
          'samples, same initial controls; dipp plans against their medoid), paired per sample '
          'over all seeds, percentage points:\n\n| subset | '
          + ' | '.join(f'ours − dipp, {v} (pp)' for v in cols.values()) + ' | n |\n'
          + '|---' * (len(cols) + 2) + '|\n')
  for name, mask in (('all samples', None), ('multimodal predictions (sample diversity > 2 m)',
                                             multi), ('unimodal predictions (<= 2 m)', ~multi)):
    cells = [paired(a_all[k], b_all[k], mask) for k in cols]
    text += f'| {name} | ' + ' | '.join(fmt(m, h, 100) for m, h, _ in cells) + \
        f' | {cells[0][2]} |\n'
  m, h, n = across_seeds(per_seed)
  text += f'| per-seed difference of rates | {fmt(m, h, 100)} | – | {n} seeds |\n'
  for kind, agents in (('closed_loop', 'log replay'), ('closed_loop_idm', 'reactive agents')):
    paths = [_eps_path(run_dir(workdir, recipe, s), kind, n) for s in seeds for n in SEEDED]
    if not all(os.path.exists(p) for p in paths):
      continue
    for key, what in cols.items():
      ca = [np.array([e.get(key, np.nan) for e in _eps(run_dir(workdir, recipe, s), kind, 'ours')])
            for s in seeds]
      cb = [np.array([e.get(key, np.nan) for e in _eps(run_dir(workdir, recipe, s), kind, 'dipp')])
            for s in seeds]
      m, h, n = paired(np.concatenate(ca), np.concatenate(cb))
      text += (f'\nClosed loop ({agents}), {what}: rate ours − dipp over {n} episodes (all '
               f'seeds) {fmt(m, h, 100)} pp (per seed: '
               + ', '.join(f'{(a.mean() - b.mean()) * 100:.1f}' for a, b in zip(ca, cb)) + ').')
    text += '\n'
  text += (f'\nPrediction diversity (mean over samples of the largest per-agent mean pairwise '
           f'endpoint distance across the M samples): {div_all.mean():.2f} m; '
           f'{multi.mean() * 100:.0f}% of samples above 2 m.\n\n')
  return text + _diversity_by_step(workdir, recipe, seeds)


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--size', default='full', choices=('full', 'smoke'))
  ap.add_argument('--seeds', default='0,1,2')
  ap.add_argument('--workdir', default='runs/results')
  ap.add_argument('--out', default='bench/results/synthetic.md')
  ap.add_argument('--ablations', default=','.join(ALL), help='methods run on the first seed')
  ap.add_argument('--recipes', default='default,diverse',
                  help=f'joint-stage recipes {list(RECIPES)} (the first gets the ablations; every '
                  'one gets ours and dipp on every seed)')
  ap.add_argument('--no_vanilla_il', action='store_true', help='skip the vanilla-IL network')
  ap.add_argument('--no_fixed_weights', action='store_true',
                  help='skip the run trained with constant cost weights')
  ap.add_argument('--no_vector', action='store_true',
                  help='skip Table II\'s vectorized-map runs (one per seed)')
  ap.add_argument('--no_gameformer', action='store_true',
                  help='skip the GameFormer baseline runs (one per seed)')
  ap.add_argument('--progress', action='store_true')
  ap.add_argument('--real_only', action='store_true',
                  help='only the real-data anecdotes, with the trained runs in --workdir')
  args = ap.parse_args()
  if args.real_only:
    return real_only(args)
  seeds = [int(s) for s in args.seeds.split(',')]
  recipes = args.recipes.split(',')
  t_start = time.perf_counter()
  results = {r: {} for r in recipes}
  train_time = {}
  for r in recipes:
    for s in seeds:
      abl = tuple(args.ablations.split(',')) if (s, r) == (seeds[0], recipes[0]) else SEEDED
      results[r][s], train_time[r, s] = train_and_eval(seed_config(args.size, s, r),
                                                       run_dir(args.workdir, r, s), abl,
                                                       args.progress)
  main_res = results[recipes[0]]
  if not args.no_gameformer:
    for s in seeds:
      res, train_time['gameformer', s] = train_and_eval(
          gameformer_config(args.size, s), os.path.join(args.workdir, 'gameformer', f'seed{s}'),
          tuple(gameformer.get_config(args.size).eval.ablations), args.progress)
      merge_gameformer_rows(main_res[s], res)
  # separately trained seed-0 runs: (row name, config, method evaluated, skipped?)
  extra = (('vanilla_il', vanilla_il_config, 'il', args.no_vanilla_il),
           ('fixed_weights', fixed_weights_config, 'ours', args.no_fixed_weights))
  for row, make_config, method, skip in extra:
    if skip:
      continue
    res, train_time[row, seeds[0]] = train_and_eval(
        make_config(args.size, seeds[0]), os.path.join(args.workdir, row, f'seed{seeds[0]}'),
        (method,), args.progress)
    for mode in ('open_loop', 'closed_loop'):
      if method in res[mode]:
        main_res[seeds[0]][mode][row] = res[mode][method]
  vector = {}
  if not args.no_vector:             # Table II: the vectorized-map encoder, same budget
    for s in seeds:
      c = seed_config(args.size, s)
      c.predictor.encoder = 'vector'
      c.eval.closed_loop.reactive = ()
      wd = os.path.join(args.workdir, 'vector', f'seed{s}')
      vector[s], train_time['vector', s] = train_and_eval(c, wd, ('ours',), args.progress,
                                                          closed_loop=False)
  cfg0 = seed_config(args.size, seeds[0])
  fig_dir = os.path.join(os.path.dirname(os.path.abspath(args.out)), 'synthetic')
  os.makedirs(fig_dir, exist_ok=True)
  for f in main_res[seeds[0]]['figures']:
    shutil.copy(f, os.path.join(fig_dir, os.path.basename(f)))
  curves = os.path.join(args.workdir, f'seed{seeds[0]}', 'curves.png')
  if os.path.exists(curves):
    shutil.copy(curves, os.path.join(fig_dir, 'curves.png'))

  text = header('Results on synthetic data (issue #7)')
  text += (f'Config `configs/synthetic.py` ({args.size}): {cfg0.input.train_scenes} training '
           f'scenes ({cfg0.train.num_steps} steps at batch {cfg0.batch_size}, '
           f'{cfg0.train.pretrain_steps} of them pre-training), evaluated on '
           f'{cfg0.input.val_scenes} held-out scenes (open loop: every 7 s window; closed loop: '
           f'{cfg0.eval.closed_loop.num_scenes} longer scenes, {cfg0.eval.closed_loop.horizon} s). '
           f'Seeds {seeds}, joint-stage recipes {recipes} (`RECIPES` in bench/synthetic.py). '
           'Training minutes on this machine: '
           + ', '.join(f'{k[0]}/{k[1]} {v:.1f}' for k, v in train_time.items()) + '.\n\n'
           f'Every number below was made by code version `{code_version()}` (the last commit '
           'touching the code; cached runs and evaluations are reused only when their code '
           'version and config hash match).\n\n')
  if KNOWN_DEFECTS:
    text += ('**Known defects these numbers still carry** (open issues):\n\n'
             + ''.join(f'- {d}\n' for d in KNOWN_DEFECTS) + '\n')
  methods = ('ours', 'dipp', 'gameformer', 'gameformer_modes', 'ours@first', 'vanilla_il', 'il',
             'il_prediction', 'gameformer_il', 'oracle')
  groups = (('Open loop (Table III): methods', 'open_loop', ol.TABLE3, methods),
            ('Open loop (Table V): ablations', 'open_loop', ol.TABLE3,
             ('ours', 'ours@first', 'no_init', 'ctrv', 'fixed_weights', 'swap_weights')),
            ('Open loop (Table VI): number of samples M', 'open_loop', ol.TABLE3,
             ('m5', 'm10', 'm20')),   # m10 is ours on the first seed
            ('Open loop: CVaR level delta (beyond the paper)', 'open_loop', ol.TABLE3,
             ('ours@first', 'delta0.3', 'delta1.0')),
            ('Closed loop, log replay (Table IV)', 'closed_loop', cl.TABLE4, methods + ALL),
            ('Closed loop, reactive agents (IDM; beyond the paper)', 'closed_loop_idm',
             cl.TABLE4, methods + ALL))
  for title, mode, cols, names in groups:
    names = list(dict.fromkeys(names))
    if not any(n in main_res[s].get(mode, {}) for n in names for s in seeds):
      continue
    text += (f'## {title}\n\nRecipe `{recipes[0]}`. ours / DIPP-style: mean over seeds ± '
             f't-interval of the seed means; other rows: seed {seeds[0]}, mean ± 95% CI over '
             'samples.\n\n')
    text += table(main_res, seeds, mode, cols, names)
    for r in recipes[1:]:
      if 'ours' in names and any(results[r][s].get(mode) for s in seeds):
        text += f'Recipe `{r}`, same scenes:\n\n' + table(results[r], seeds, mode, cols, SEEDED)
  if vector:
    from bench import table2         # imports this module
    res2, speed, csvs = {}, {}, {}
    for s in seeds:
      for enc, wd in (('graph', run_dir(args.workdir, recipes[0], s)),
                      ('vector', os.path.join(args.workdir, 'vector', f'seed{s}'))):
        res2[enc, s] = main_res[s] if enc == 'graph' else vector[s]
        speed[enc, s] = table2.stage_speed(os.path.join(wd, 'metrics.csv'),
                                           cfg0.train.pretrain_steps)
        csvs[enc, s] = read_csv(os.path.join(wd, 'eval', 'open_loop_ours.csv'))
    text += ('## Table II: directed lane graph vs vectorized map\n\nRecipe '
             f'`{recipes[0]}`, the graph rows are ours above. ' + table2.table_text(
                 res2, speed, csvs, seeds, cfg0))

  text += paired_table(args.workdir, seeds[0])
  text += paired_gameformer(args.workdir, seeds)
  text += '## Does planning against M samples with CVaR collide less than one prediction?\n\n'
  for r in recipes:
    text += central(args.workdir, r, seeds)

  # Real data anecdotes
  text += _real(args, cfg0, seeds[0])
  text += ('\n## Figures\n\n' + '\n'.join(f'- `{os.path.relpath(os.path.join(fig_dir, f), os.path.dirname(os.path.abspath(args.out)))}`'
                                          for f in sorted(os.listdir(fig_dir))) + '\n')
  text += f'\nWhole run: {(time.perf_counter() - t_start) / 60:.1f} min.\n'
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, 'w') as f:
    f.write(text)
  print(text)


def _reuse(wd, ablations, key):
  """A finished evaluation of this run with these ablations made by the same code and config
  (`key`), or None."""
  res = _load_json(os.path.join(wd, 'eval', 'results.json'))
  if (res is None or res.get('provenance') != key
      or not all(a in res['open_loop'] for a in ablations)):
    return None
  d = os.path.join(wd, 'eval')
  res['figures'] = [os.path.join(d, f) for f in sorted(os.listdir(d)) if f.endswith('.png')]
  return res


def _diversity_by_step(workdir, recipe, seeds):
  """Validation sample diversity and minADE at each validation step, per seed (metrics.csv)."""
  curves = {}
  for s in seeds:
    path = os.path.join(run_dir(workdir, recipe, s), 'metrics.csv')
    if not os.path.exists(path):
      continue
    with open(path) as f:
      for r in csv.reader(f):
        if len(r) == 4 and r[1] == 'val' and r[2] in ('diversity', 'min_ade'):
          curves.setdefault(int(r[0]), {}).setdefault(s, {})[r[2]] = float(r[3])
  if not curves:
    return ''
  text = ('Validation during training (from each seed\'s `metrics.csv`): sample diversity m / '
          'minADE m.\n\n| step | ' + ' | '.join(f'seed {s}' for s in seeds) + ' |\n'
          + '|---' * (len(seeds) + 1) + '|\n')
  for step in sorted(curves):
    cells = [f"{curves[step][s]['diversity']:.2f} / {curves[step][s]['min_ade']:.2f}"
             if s in curves[step] and len(curves[step][s]) == 2 else '–' for s in seeds]
    text += f'| {step} | ' + ' | '.join(cells) + ' |\n'
  return text + '\n'


def _eps_path(wd, kind, name):
  return os.path.join(wd, 'eval', f'{kind}_{name}.json')


def _eps(wd, kind, name):
  with open(_eps_path(wd, kind, name)) as f:
    return json.load(f)


REAL_METHODS = ('ours', 'dipp')   # the seed run's methods on the real samples (+ GameFormer's)


def _real_items():
  """(source, the raw inputs of the shared real samples: WOMD TFRecord files / AV2 scenario
  directories)."""
  av2 = os.path.join(REAL, 'av2')
  return (('womd', [os.path.join(REAL, 'waymo', 'motion_data_one_scenario.tfrecord')]),
          ('av2', [os.path.join(av2, d) for d in sorted(os.listdir(av2))
                   if os.path.isdir(os.path.join(av2, d))]))


def _real_runs(args, cfg0, seed):
  """(label, config, workdir, {table row: method}) of the trained runs shown on real data: the
  seed run (ours, DIPP-style) and, where it was trained, the same seed's GameFormer run."""
  runs = [('ours', cfg0, os.path.join(args.workdir, f'seed{seed}'),
           {m: m for m in REAL_METHODS})]
  gwd = os.path.join(args.workdir, 'gameformer', f'seed{seed}')
  if not args.no_gameformer and os.path.isdir(os.path.join(gwd, 'checkpoints')):
    runs.append(('gameformer', gameformer_config(args.size, seed), gwd,
                 {r: m for r, m in GAMEFORMER_ROWS.items() if m != 'il'}))
  return runs


def _real(args, cfg0, seed):
  """Runs the seed's trained models on the shared real samples (anecdotes): open loop on the
  converted windows, and closed loop (log replay and reactive agents) on the raw scenarios
  through evaluate.py's real-scene path (`eval.closed_loop.source` womd / av2)."""
  from jaxplan.data import convert
  from jaxplan.data.features import FeatureConfig
  text = ('## Real data (anecdotes: one WOMD and one AV2 scenario, models trained on '
          'synthetic)\n\n')
  if not os.path.isdir(REAL):
    return text + f'Skipped: {REAL} is absent.\n'
  fcfg = FeatureConfig.from_config(cfg0.data)
  runs = _real_runs(args, cfg0, seed)
  text += (f'Seed {seed}\'s runs: ' + ', '.join(f'`{os.path.relpath(wd, args.workdir)}` '
                                                f'({", ".join(rows)})'
                                                for _, _, wd, rows in runs) + '.\n\n')
  opened = '| source | windows | method | collision % | off-route % | L2@5s m | minADE m |\n'
  opened += '|---|---|---|---|---|---|---|\n'
  closed = ('| source | agents | method | steps | status | drove into | progress m | '
            'log progress m | min speed m/s | L2@5s m | agents checked |\n'
            '|---|---|---|---|---|---|---|---|---|---|---|\n')
  for source, items in _real_items():
    out = os.path.join(args.workdir, 'real', source)
    shutil.rmtree(out, ignore_errors=True)       # convert resumes: a fresh run counts them all
    summary = convert.run(source, items, out, fcfg=fcfg, progress=False)
    for label, cfg, wd, rows in runs:
      c = cfg.copy_and_resolve_references()
      c.input.source = 'shards'
      c.input.val_dir = out
      c.input.train_dir = out
      c.eval.figures = min(3, summary['samples']) if label == 'ours' else 0
      cl_cfg = c.eval.closed_loop
      cl_cfg.source, cl_cfg.input, cl_cfg.gifs = source, items[0], 0
      cl_cfg.ablations = cl_cfg.reactive = tuple(rows.values())
      ev_out = os.path.join(args.workdir, 'real', f'{source}_{label}_eval')
      res = evaluate(c, wd, tuple(rows.values()), closed_loop=True, out=ev_out,
                     progress=False, open_loop=summary['samples'] > 0)
      for row, method in rows.items():
        ci = res['open_loop'].get(method)
        if ci is not None:
          opened += (f"| {source} | {summary['samples']} | {row} | "
                     f"{ci['collision'][0] * 100:.0f} | {ci['off_route'][0] * 100:.0f} | "
                     f"{ci['plan_l2_5s'][0]:.2f} | {ci['min_ade'][0]:.2f} |\n")
        for kind, agents in (('closed_loop', 'log'), ('closed_loop_idm', 'reactive')):
          path = os.path.join(ev_out, f'{kind}_{method}.json')
          if not os.path.exists(path):
            continue
          for e in _load_json(path):
            log_prog = _log_progress(res['scenes'], e)
            closed += (f"| {source} {e['scenario'][:8]} | {agents} | {row} | {e['steps']} | "
                       f"{e['status']} | {e['collision_ahead']:.0f} | {e['progress']:.1f} | "
                       f"{log_prog:.1f} | {e['min_speed']:.2f} | {e['l2_5s']:.2f} | "
                       f"{e['checked_agents']} |\n")
      if label == 'ours' and res['figures']:
        dst = os.path.join(os.path.dirname(os.path.abspath(args.out)), 'synthetic',
                           f'real_{source}_scenarios.png')
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        shutil.copy(res['figures'][0], dst)
  return (text + '### Open loop (the converted windows)\n\n' + opened
          + '\n### Closed loop (the raw scenario, from its first step with a full history; '
          f'{cfg0.eval.closed_loop.horizon:g} s or to the log\'s end)\n\n' + closed
          + '\nOne episode per row: status horizon = reached the horizon or the log\'s end; '
          '"agents checked": the agents valid at some simulated step, every one tested for '
          'collision with the EV.\n')


def _log_progress(scenes, ep):
  """The logged EV's path length over the episode's steps (m), for the episode's scenario."""
  sc = next(s for s in scenes if s.scenario_id == ep['scenario'])
  t0 = sc.current_index
  xy = sc.tracks[sc.sdc_index, t0:t0 + ep['steps'] + 1, :2]
  ok = sc.tracks[sc.sdc_index, t0:t0 + ep['steps'] + 1, VALID] > 0.5
  xy = xy[ok]
  return float(np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum()) if len(xy) > 1 else 0.0


def real_only(args):
  """`--real_only`: only the real-data section, with the runs already in args.workdir
  (whatever code version trained them: the report says which), written to args.out."""
  seeds = [int(s) for s in args.seeds.split(',')]
  cfg0 = seed_config(args.size, seeds[0])
  prov = _load_json(os.path.join(args.workdir, f'seed{seeds[0]}', 'provenance.json')) or {}
  text = header('Real data anecdotes (models trained on synthetic data)')
  text += (f'The runs of `python bench/synthetic.py` in `{args.workdir}`, trained by code '
           f'version `{prov.get("train", {}).get("code", "unknown")}`; evaluated by this '
           f'command\'s code version `{code_version()}`.\n\n')
  write(os.path.abspath(args.out), text + _real(args, cfg0, seeds[0]))


if __name__ == '__main__':
  main()
