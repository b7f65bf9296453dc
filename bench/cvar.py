"""The paper's central question on the risk suite, with the true future distribution: does
planning against M samples with CVaR avoid collisions that one prediction does not?

  python bench/cvar.py [--seeds 60] [--draws 10] [--families crossing,lead_brake,...]
      [--ps 0.1,0.3,0.5] -> bench/results/cvar.md, bench/results/cvar/cvar_vs_p.png

Per risk family (`jaxplan.data.risk`) and probability p of the dangerous mode, on held-out
windows (the scene's "now"), the planner (configs/default.py's planner, its default weights,
the test setting: 50 GN iterations, zero initial controls: keep the current speed) is given

- `cvar d`: all M true re-draws of the future (future seeds 0..M-1) with CVaR at delta d;
- `one draw`: one true re-draw (future seed 0);
- `medoid`: the medoid of the M re-draws (DIPP-style: one prediction, the most central);
- `oracle`: the logged future itself (the draw everything is scored against);

and every plan is scored against the logged future (future_seed None, an independent draw of
the same distribution): collision (oriented boxes), drove into an agent, progress (planned path
length over the log's), max |acceleration| and max |jerk|. Paired differences against
`one draw` over the same windows with 95 % t-intervals. No training: the upper bound of what
CVaR can buy with a perfect predictor (issue #16, item 1). With `--trained RUN[,RUN...]` also
each trained predictor's rows (`learned cvar`, `learned medoid`: its M samples with CVaR, their
medoid), planned the same way, and their paired differences (item 4):

  python bench/cvar.py --rows "one draw,cvar 0.1" --trained runs/synthetic,runs/risk \
      --config configs/synthetic.py,configs/risk.py --labels default,risk
"""
import argparse
import dataclasses
import functools
import json
import multiprocessing as mp
import os
import pickle
import re
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from bench.common import across_seeds, header, table, write  # noqa: E402
from configs import default as default_config  # noqa: E402
from jaxplan.batch import collate  # noqa: E402
from jaxplan.data import risk  # noqa: E402
from jaxplan.data.features import FeatureConfig, make_sample, prepare  # noqa: E402
from jaxplan.eval import baselines, metrics as M, true_closed_loop  # noqa: E402
from jaxplan.model import SolverSettings, constant_weights, ev_state  # noqa: E402
from jaxplan.planner import PlannerConfig  # noqa: E402

DELTAS = (0.1, 0.3, 0.5)


def window(family, seed, p, num_draws, fcfg):
  """(log Sample at the scene's now, draws' futures [J, A, T, 5], their validity [J, A, T],
  the log's mode, the draws' modes [J])."""
  log = risk.generate_risk_scene(family, seed, p)
  t = log.current_index
  prep = prepare(log, fcfg)
  ref = make_sample(log, t, fcfg, prep, local_map=False)
  fut, ok = [], []
  for j in range(num_draws):
    s = make_sample(risk.generate_risk_scene(family, seed, p, future_seed=j), t, fcfg, prep,
                    local_map=False)
    if not np.array_equal(s.agents, ref.agents):
      raise RuntimeError(f'risk {family} seed {seed}: draw {j} changed the past')
    fut.append(s.future)
    ok.append(s.future_valid)
  modes = [risk.dangerous_mode(family, seed, p, j) for j in range(num_draws)]
  return ref, np.stack(fut), np.stack(ok), risk.dangerous_mode(family, seed, p), np.array(modes)


def make_rows(planner_cfg, settings, weights, names=None, learned=None):
  """row name -> jitted fn(batch, draws [B, J, A, T, 5], key) -> metrics dict of [B] arrays
  (the rows in `names`, default all). learned = (model, params, M), or {label: (model, params,
  M)} for several trained runs: also each trained predictor's rows, its M DDIM samples with
  CVaR (`learned cvar`, ours) and their medoid (`learned medoid`, DIPP-style), named
  `learned cvar (label)` where a label is given, planned exactly like the true-distribution
  rows (same weights, same zero initial controls: only the futures differ)."""
  def plan_against(batch, futures, cfg):
    """futures [B, M, A, T, 5] (EV at 0, ignored): the plan [B, T, 4] from zero controls."""
    return true_closed_loop.plan_against(batch, futures, weights, cfg, settings)

  def score(batch, res):
    st = res.states
    ok = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
    args = (st, batch.agents_size[:, 0], batch.future[:, 1:], batch.agents_size[:, 1:], ok)
    hit, _ = M.collision(*args, 'box')
    into = M.collision_ahead(*args)
    path = lambda xy: jnp.sum(jnp.linalg.norm(jnp.diff(jnp.concatenate(
        [jnp.zeros_like(xy[:, :1]), xy], 1), axis=1), axis=-1), -1)
    log_len = path(jnp.where(batch.future_valid[:, 0, :, None], batch.future[:, 0, :, :2], 0.0))
    v = jnp.concatenate([ev_state(batch)[:, 3:4], st[..., 3]], 1)        # [B, T + 1]
    acc = jnp.diff(v, axis=1) / planner_cfg.dt
    jerk = jnp.diff(acc, axis=1) / planner_cfg.dt
    return dict(collision=hit, into=into, progress=path(st[..., :2]) / jnp.maximum(log_len, 1.0),
                acc=jnp.abs(acc).max(-1), jerk=jnp.abs(jerk).max(-1), converged=res.converged)

  def row(pick, cfg):
    return jax.jit(lambda b, d, k: score(b, plan_against(b, pick(b, d, k), cfg)))

  def medoid(b, d):
    valid = b.agents_valid[:, :, -1:] & jnp.ones_like(b.future_valid)
    i = baselines.medoid(d, valid)
    return jnp.take_along_axis(d, i[:, None, None, None, None], 1)

  rows = {f'cvar {d:g}': row(lambda b, dr, k: dr,
                             dataclasses.replace(planner_cfg, cvar_delta=d)) for d in DELTAS}
  rows['one draw'] = row(lambda b, dr, k: dr[:, :1], planner_cfg)
  rows['medoid'] = row(lambda b, dr, k: medoid(b, dr), planner_cfg)
  rows['oracle'] = row(lambda b, dr, k: b.future[:, None], planner_cfg)
  if learned is not None and not isinstance(learned, dict):
    learned = {'': learned}
  for label, (model, params, m) in (learned or {}).items():
    def samples(prm, b, k, model=model, m=m):
      """The trained predictor's M joint futures as states [B, M, A, T, 5] (EV frame)."""
      enc = model.net.encode(prm, b)
      return model.net.states(enc, model.net.sample(prm, enc, k, num_samples=m))

    def learned_row(pick, params=params):
      # the parameters enter as an argument (Flax modules cannot close over concrete arrays
      # from outside the trace)
      fn = jax.jit(lambda prm, b, d, k: score(b, plan_against(b, pick(prm, b, k), planner_cfg)))
      return functools.partial(fn, params)
    suffix = f' ({label})' if label else ''
    rows['learned cvar' + suffix] = learned_row(samples)
    rows['learned medoid' + suffix] = learned_row(
        lambda prm, b, k, samples=samples: medoid(b, samples(prm, b, k)))
  unknown = set(names or ()) - set(rows)
  if unknown:
    raise ValueError(f'bench/cvar.py: unknown rows {sorted(unknown)}; known: {list(rows)}')
  return {k: v for k, v in rows.items() if names is None or k in names}


def _window(job):
  return window(*job)


def run(families, ps, seeds, num_draws, batch_size, config, rows=None, workers=1,
        progress=True, learned=None):
  """{(family, p): {row: {metric: [S] array}, '_dangerous': [S] log modes}}. learned: see
  `make_rows` (the learned rows sample with key fold_in(0, window index))."""
  fcfg = FeatureConfig()                         # configs/default.py's data section
  pcfg = PlannerConfig.from_config(config.planner)
  settings = SolverSettings.from_config(config.planner.test)
  weights = {k: jnp.asarray(v, jnp.float32) for k, v in constant_weights(config)
             if k in pcfg.terms}
  rows = make_rows(pcfg, settings, weights, rows, learned)
  key = jax.random.key(0)
  out = {}
  for family in families:
    for p in ps:
      jobs = [(family, s, p, num_draws, fcfg) for s in seeds]
      bar = dict(total=len(jobs), desc=f'{family} p={p:g} scenes', disable=not progress)
      if workers > 1:                                   # the generator is pure Python
        with mp.get_context('spawn').Pool(workers) as pool:
          wins = list(tqdm(pool.imap(_window, jobs, chunksize=4), **bar))
      else:
        wins = [window(*j) for j in tqdm(jobs, **bar)]
      res = {name: {} for name in rows}
      for lo in range(0, len(wins), batch_size):
        chunk = wins[lo:lo + batch_size]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch_size - n)                  # one compiled shape
        batch = collate([w[0] for w in chunk])
        draws = jnp.asarray(np.stack([w[1] for w in chunk]))
        for name, fn in rows.items():
          for k, v in jax.device_get(fn(batch, draws, jax.random.fold_in(key, lo))).items():
            res[name].setdefault(k, []).append(np.asarray(v)[:n])
      out[(family, p)] = {name: {k: np.concatenate(v) for k, v in r.items()}
                          for name, r in res.items()}
      out[(family, p)]['_dangerous'] = np.array([w[3] for w in wins])
      out[(family, p)]['_draw_dangerous'] = np.stack([w[4] for w in wins])
  return out


def _ci(x):
  x = np.asarray(x, float)
  if len(x) < 2:
    return float(np.mean(x)), float('nan')
  from scipy import stats
  return float(np.mean(x)), float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1)
                                   / np.sqrt(len(x)))


def _seeded(row):
  """(recipe row, seed) of a learned row labelled NAME_sK ('learned cvar (risk)', '1'), else
  (row, None)."""
  m = re.fullmatch(r'(learned \w+) \((.+)_s(\d+)\)', row)
  return (f'{m.group(1)} ({m.group(2)})', m.group(3)) if m else (row, None)


def figure(out, path):
  """Collision rate and progress against p, one panel per family, one line per row (the rows of
  trained runs labelled NAME_sK: one line per NAME, the mean over its seeds, dashed)."""
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  families = list(dict.fromkeys(f for f, _ in out))
  lines = {}
  for r in (r for r in next(iter(out.values())) if not r.startswith('_')):
    lines.setdefault(_seeded(r)[0], []).append(r)
  fig, axes = plt.subplots(2, len(families), figsize=(3.2 * len(families), 5.6), squeeze=False,
                           sharex=True)
  for j, fam in enumerate(families):
    ps = sorted(p for f, p in out if f == fam)
    colors = plt.get_cmap('tab10' if len(lines) <= 10 else 'tab20')
    for k, (name, members) in enumerate(lines.items()):
      style = '--' if name.startswith('learned') else '-'
      for i, (metric, scale) in enumerate((('collision', 100), ('progress', 1))):
        axes[i, j].plot(ps, [scale * np.mean([np.mean(out[(fam, p)][r][metric]) for r in members])
                             for p in ps], 'o' + style, label=name, lw=1.5, ms=4,
                        color=colors(k % colors.N))
    axes[0, j].set_title(fam)
    axes[1, j].set_xlabel('p (dangerous mode)')
  axes[0, 0].set_ylabel('collision % (vs the log)')
  axes[1, 0].set_ylabel('progress (of the log)')
  handles, labels = axes[0, 0].get_legend_handles_labels()
  fig.legend(handles, labels, loc='center left', bbox_to_anchor=(1.0, 0.5), fontsize=8)
  fig.tight_layout()
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches='tight')
  plt.close(fig)


def seed_summary(out, rows) -> list:
  """Markdown lines over the seeds of trained runs labelled NAME_sK (`--labels`): per family and
  p, each NAME's learned cvar / medoid collision rate as mean ± t-interval over its seeds, and
  every later NAME's rates minus the first NAME's over the seeds both have (each seed's
  difference of rates over the same windows, then across seeds). [] with fewer than 2 seeds."""
  groups = {}
  for r in rows:
    recipe, seed = _seeded(r)
    if seed is not None and recipe.startswith('learned cvar (') \
        and r.replace('learned cvar', 'learned medoid', 1) in rows:
      groups.setdefault(recipe[len('learned cvar ('):-1], []).append(seed)
  groups = {k: v for k, v in groups.items() if len(v) >= 2}
  if not groups:
    return []
  rate = lambda o, row: 100 * float(np.mean(o[row]['collision']))
  head, t = ['family', 'p'], []
  for name, seeds in groups.items():
    head += [f'learned cvar ({name}, {len(seeds)} seeds)', f'learned medoid ({name})']
  for (f, p), o in out.items():
    cells = [f, f'{p:g}']
    for name, seeds in groups.items():
      for kind in ('cvar', 'medoid'):
        m, h, _ = across_seeds([rate(o, f'learned {kind} ({name}_s{k})') for k in seeds])
        cells.append(f'{m:.1f} ± {h:.1f}')
    t.append(cells)
  lines = ['\n### Trained runs over their seeds: collision % (mean ± 95 % t-interval over the '
           'seeds\' rates)\n', table(head, t)]
  names = list(groups)
  for a, b in ((a, names[0]) for a in names[1:]):
    common = [k for k in groups[a] if k in groups[b]]
    if len(common) < 2:
      continue
    t = []
    for (f, p), o in out.items():
      cells = [f, f'{p:g}']
      for kind in ('cvar', 'medoid'):
        m, h, _ = across_seeds([rate(o, f'learned {kind} ({a}_s{k})')
                                - rate(o, f'learned {kind} ({b}_s{k})') for k in common])
        cells.append(f'{m:+.1f} ± {h:.1f}')
      t.append(cells)
    lines += [f'\n### `{a}` − `{b}` over {len(common)} seeds (pp, collision; mean ± 95 % '
              't-interval over the seeds\' differences)\n',
              table(['family', 'p', 'learned cvar', 'learned medoid'], t)]
  return lines


def report(out, args, seconds) -> str:
  rows = [r for r in next(iter(out.values())) if not r.startswith('_')]
  lines = [header('CVaR on the risk suite against the true distribution'),
           f'{len(args.seeds)} windows per family and p (scene seeds {args.seeds[0]}..'
           f'{args.seeds[-1]}), M = {args.draws} true re-draws; the planner of configs/default.py '
           f'(safety `{args.safety}`, default weights, 50 GN iterations, zero initial controls); '
           f'every plan scored against the logged future. Run time {seconds / 60:.1f} min.\n',
           'Share of windows whose *logged* future took the dangerous mode (the empirical p), '
           'and of windows with at least one dangerous draw among the M:\n']
  t = [[f, f'{p:g}', f'{100 * o["_dangerous"].mean():.0f} %',
        f'{100 * o["_draw_dangerous"].any(1).mean():.0f} %'] for (f, p), o in out.items()]
  lines.append(table(['family', 'p', 'log dangerous', 'any draw dangerous'], t))
  for metric, label, scale in (('collision', 'collision %', 100), ('into', 'drove into %', 100),
                               ('progress', 'progress (of the log)', 1),
                               ('acc', 'max |acc| m/s^2', 1), ('jerk', 'max |jerk| m/s^3', 1)):
    lines.append(f'\n### {label} (mean ± 95 % interval over windows)\n')
    t = []
    for (f, p), o in out.items():
      t.append([f, f'{p:g}'] + [f'{scale * m:.1f} ± {scale * h:.1f}' for m, h in
                                (_ci(o[r][metric]) for r in rows)])
    lines.append(table(['family', 'p'] + rows, t))
  if 'one draw' not in rows:
    return '\n'.join(lines)
  lines.append('\n### Paired difference from `one draw`, collision (pp, mean ± 95 % interval)\n')
  t = []
  for (f, p), o in out.items():
    base = o['one draw']['collision'].astype(float)
    t.append([f, f'{p:g}'] + [f'{100 * m:+.1f} ± {100 * h:.1f}' for m, h in
                              (_ci(o[r]['collision'].astype(float) - base) for r in rows
                               if r != 'one draw')])
  lines.append(table(['family', 'p'] + [r for r in rows if r != 'one draw'], t))
  suffixes = [r[len('learned cvar'):] for r in rows
              if r.startswith('learned cvar') and 'learned medoid' + r[len('learned cvar'):] in rows]

  def paired(a, b, what):
    lines.append(f'\n### {what}: `{a}` − `{b}` (pp, collision; mean ± 95 % interval)\n')
    t = []
    for (f, p), o in out.items():
      d = {k: o[a][k].astype(float) - o[b][k].astype(float) for k in ('collision', 'progress')}
      m, h = _ci(d['collision'])
      pm, ph = _ci(d['progress'])
      t.append([f, f'{p:g}', f'{100 * m:+.1f} ± {100 * h:.1f}', f'{pm:+.2f} ± {ph:.2f}'])
    lines.append(table(['family', 'p', 'collision pp', 'progress'], t))
  for sfx in suffixes:
    paired('learned cvar' + sfx, 'learned medoid' + sfx, 'The learned predictor' + sfx)
  if len(suffixes) >= 2:
    paired('learned cvar' + suffixes[1], 'learned cvar' + suffixes[0], 'Two trained predictors')
  lines.extend(seed_summary(out, rows))
  n = len(args.seeds)
  lines.append(f'\nPower: with n = {n} paired windows, a 95 % interval of a paired difference of '
               f'rates has half-width about 1.96 * sqrt(discordant share / n); telling 2 pp from 0 '
               f'needs that below 2 pp, i.e. n >= 1.96^2 * q / 0.02^2 = '
               f'{int(1.96 ** 2 * 0.1 / 4e-4)}'
               f' windows at a discordant share q = 10 %.\n')
  return '\n'.join(lines)


def run_seed(run_dir: str, default: int) -> int:
  """The seed a train.py run was trained with (its config.json; `default` without one): the
  runs of one config with --config.seed K load with that config."""
  path = os.path.join(run_dir, 'config.json')
  if not os.path.exists(path):
    return default
  with open(path) as f:
    return int(json.load(f).get('seed', default))


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--families', default=','.join(risk.FAMILIES))
  ap.add_argument('--ps', default='0.1,0.3,0.5')
  ap.add_argument('--seeds', type=int, default=60, help='windows (scene seeds) per family and p')
  ap.add_argument('--first_seed', type=int, default=100000, help='away from the training seeds')
  ap.add_argument('--draws', type=int, default=10, help='M: true re-draws given to the planner')
  ap.add_argument('--batch_size', type=int, default=20)
  ap.add_argument('--safety', default='circles', choices=('circles', 'frenet'))
  ap.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                  help='processes generating the scenes')
  ap.add_argument('--rows', default=None, help='comma-separated subset of the rows')
  ap.add_argument('--trained', default=None,
                  help='train.py workdirs, comma-separated: add their predictors\' rows (learned '
                  'cvar / medoid; named by --labels where more than one)')
  ap.add_argument('--config', default='configs/synthetic.py',
                  help='the config the --trained runs were trained with (one, or one per run)')
  ap.add_argument('--labels', default=None,
                  help='names of the --trained runs in the rows (default: their folder names)')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'cvar.md'))
  ap.add_argument('--save', default=None,
                  help='also pickle the per-window results (and the run\'s settings) here')
  ap.add_argument('--report_from', default=None,
                  help='a --save file: write the report and figure from it, run nothing')
  args = ap.parse_args(argv)
  if args.report_from:
    with open(args.report_from, 'rb') as f:
      saved = pickle.load(f)
    args.seeds, args.draws, args.safety = saved['seeds'], saved['draws'], saved['safety']
    _write_report(saved['out'], args, saved['seconds'])
    return saved['out']
  families = [f for f in args.families.split(',') if f]
  for f in families:
    if f not in risk.FAMILIES:
      ap.error(f'--families: unknown family {f!r}; known: {",".join(risk.FAMILIES)}')
  ps = [float(x) for x in args.ps.split(',')]
  config = default_config.get_config()
  config.planner.safety = args.safety
  args.seeds = list(range(args.first_seed, args.first_seed + args.seeds))
  learned = None
  if args.trained:
    from jaxplan.cli import load_config
    from jaxplan.data import pipeline
    from jaxplan.train.checkpoint import load_trained
    runs = args.trained.split(',')
    configs = args.config.split(',')
    if len(configs) not in (1, len(runs)):
      ap.error(f'--config: one config, or one per --trained run ({len(runs)}), got {len(configs)}')
    labels = (args.labels.split(',') if args.labels else
              [os.path.basename(os.path.normpath(r)) for r in runs] if len(runs) > 1 else [''])
    if len(labels) != len(runs):
      ap.error(f'--labels: one per --trained run ({len(runs)}), got {len(labels)}')
    learned = {}
    for run_dir, spec, label in zip(runs, configs * len(runs) if len(configs) == 1 else configs,
                                    labels):
      tcfg = load_config(spec)
      tcfg.seed = run_seed(run_dir, tcfg.seed)
      model, params, _ = load_trained(tcfg, run_dir, pipeline.make_source(tcfg, 'train'))
      learned[label] = (model, params, tcfg.eval.num_samples)
  t0 = time.time()
  out = run(families, ps, args.seeds, args.draws, args.batch_size, config,
            args.rows.split(',') if args.rows else None, args.workers, learned=learned)
  seconds = time.time() - t0
  if args.save:
    with open(args.save, 'wb') as f:
      pickle.dump(dict(out=out, seeds=args.seeds, draws=args.draws, safety=args.safety,
                       seconds=seconds), f)
  _write_report(out, args, seconds)
  return out


def _write_report(out, args, seconds):
  text = report(out, args, seconds)
  fig = os.path.join(os.path.dirname(args.out), 'cvar', 'cvar_vs_p.png')
  figure(out, fig)
  rel = os.path.relpath(fig, os.path.dirname(args.out))
  text += f'\n![collision and progress against p]({rel})\n'
  write(args.out, text)


if __name__ == '__main__':
  main()
