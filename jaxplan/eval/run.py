"""Evaluation driver behind evaluate.py and the main job: open loop (Table III), closed loop
(Table IV) and figures for a trained run, each ablation one override.

    results = evaluate(config, workdir, ablations=('ours', 'dipp'), closed_loop=True)
"""
import dataclasses
import json
import os
import time

import jax
import numpy as np

from jaxplan.data import pipeline
from jaxplan.data.features import FeatureConfig
from jaxplan.eval import baselines, closed_loop as cl, distribution as dist_lib, open_loop as ol
from jaxplan.eval.reactive import IDMConfig
from jaxplan.model import PlanningModel, constant_weights
from jaxplan.nn.gameformer import GameFormerPredictor
from jaxplan.train import sharding

# name -> (method in baselines.METHODS, M override or None, planner weights constant?, CVaR delta
# override or None)
ABLATIONS = {
    'ours': ('ours', None, False, None),
    'dipp': ('dipp', None, False, None),
    'il': ('il', None, False, None),
    'il_prediction': ('il_prediction', None, False, None),
    'ctrv': ('ctrv', None, False, None),
    'no_init': ('no_init', None, False, None),
    'swap_weights': ('ours', None, True, None),     # test-time swap; see baselines.py
    'oracle': ('oracle', None, False, None),
    'm5': ('ours', 5, False, None),
    'm10': ('ours', 10, False, None),
    'm20': ('ours', 20, False, None),
    'delta0.3': ('ours', None, False, 0.3),
    'delta0.5': ('ours', None, False, 0.5),
    'delta1.0': ('ours', None, False, 1.0),
    'gameformer': ('gameformer', None, False, None),        # a predictor.kind 'gameformer' run
    'gameformer_modes': ('gameformer_modes', None, False, None),
}
GAMEFORMER_ONLY = ('gameformer', 'gameformer_modes')


def check_ablation(name: str):
  if name == 'fixed_weights':
    raise ValueError("ablation 'fixed_weights' (no learnable cost function) is a model trained "
                     "with constant weights: train with --config.train.learn_weights=False and "
                     "evaluate it as 'ours'; 'swap_weights' swaps them in at test time")
  if name not in ABLATIONS:
    raise ValueError(f'unknown ablation {name!r}; known: {sorted(ABLATIONS)}')


def resolve(config, model: PlanningModel, name: str):
  """(model, method name, M) for an ablation name."""
  check_ablation(name)
  if name in GAMEFORMER_ONLY and not isinstance(model.net, GameFormerPredictor):
    raise ValueError(f'ablation {name!r} plans with a GameFormer predictor: evaluate a run '
                     f'trained with --config.predictor.kind=gameformer')
  method, m, fixed, delta = ABLATIONS[name]
  if fixed:
    model = dataclasses.replace(model, fixed_weights=constant_weights(config))
  if delta is not None:
    model = dataclasses.replace(model, planner=dataclasses.replace(model.planner,
                                                                   cvar_delta=delta))
  return model, method, m or config.eval.num_samples


def true_distribution(config, model, params, src, key, progress: bool = False,
                      routes: str = 'kept'):
  """The model's M samples against config.eval.true_draws true draws of the future on the val
  split's first windows (`jaxplan.eval.distribution`; routes: the kind of draw,
  `jaxplan.data.redraws.ROUTES`): name -> (mean, 95% half-width, n), plus 'diversity_ratio';
  None where the source is not synthetic or true_draws is 0."""
  e = config.eval
  if config.input.source != 'synthetic' or e.true_draws <= 0:
    return None
  from jaxplan.data import redraws as redraws_lib
  red = redraws_lib.val_redraws(config, src, routes, progress)
  fn = dist_lib.make_evaluate_fn(model, e.num_samples, e.ddim_steps, e.get('scored_agents', 0))
  rows = dist_lib.run_split(fn, params, src, red, jax.random.fold_in(key, 1), e.batch_size,
                            progress)
  ci = ol.confidence(rows)
  ci['diversity_ratio'] = (dist_lib.diversity_ratio({k: v[0] for k, v in ci.items()}),
                           float('nan'), ci['diversity_true'][2])
  return ci


# results.json key and table title per kind of true draw (jaxplan.data.redraws.ROUTES)
TRUE_DISTRIBUTION = {'kept': 'true_distribution', 'redrawn': 'true_distribution_redrawn',
                     'drivers': 'true_distribution_drivers'}
TRUE_DRAWS_TITLE = {
    'kept': "True draws keeping the vehicles' hidden junction choices (true_*)",
    'redrawn': 'True draws with the hidden junction choices drawn again, the drivers kept: '
               'narrower than the future given the observable past (true_redrawn_*)',
    'drivers': "True draws with the junction choices and the other vehicles' driver parameters "
               'drawn again from their prior: wider than the future given the past '
               '(true_drivers_*)'}

CLOSED_LOOP_SOURCES = ('synthetic', 'risk', 'womd', 'av2')


def _real_scenes(source: str, pattern: str, history: int):
  """Raw WOMD / AV2 scenarios matching `pattern`, each starting at its first step with a full
  `history` (the logged current index where that is later); scenarios too short to simulate a
  step from there are refused by name."""
  import glob as glob_lib
  paths = sorted(glob_lib.glob(pattern))
  if not paths:
    raise FileNotFoundError(f'eval.closed_loop.input: no {source} input matches {pattern!r}')
  scenes = []
  if source == 'womd':
    from jaxplan.data.womd import load_womd
    for p in paths:
      scenes.extend(load_womd(p))
  else:
    from jaxplan.data.av2 import load_av2
    scenes = [load_av2(p) for p in paths]
  out = []
  for sc in scenes:
    t0 = max(sc.current_index, history - 1)
    if t0 + 1 >= sc.num_steps:
      raise ValueError(f'{sc.scenario_id}: {sc.num_steps} steps, too short for a closed loop '
                       f'after {history} history steps')
    out.append(dataclasses.replace(sc, current_index=t0))
  return out


def closed_loop_scenes(config):
  """The closed-loop scenes of config.eval.closed_loop (its `source`: synthetic or raw real)."""
  c = config.eval.closed_loop
  source = c.get('source', 'synthetic')
  if source not in CLOSED_LOOP_SOURCES:
    raise ValueError(f'eval.closed_loop.source must be one of {CLOSED_LOOP_SOURCES}, '
                     f'got {source!r}')
  if source in ('womd', 'av2'):
    return _real_scenes(source, c.input, config.data.history)
  kw = dict(config.data.synthetic)
  kw['duration'] = c.duration
  if source == 'risk':
    from jaxplan.data.risk import generate_risk_scene
    return [generate_risk_scene(c.risk.family, c.seed + i, c.risk.p, **kw)
            for i in range(c.num_scenes)]
  from jaxplan.data.synthetic import generate_scene
  return [generate_scene(c.seed + i, **kw) for i in range(c.num_scenes)]


def evaluate(config, workdir: str, ablations=None, closed_loop: bool = True, out: str = None,
             progress: bool = True, model_params=None, checkpoint: str = 'latest',
             open_loop: bool = True):
  """Runs the ablations; writes CSVs, tables (markdown) and figures to `out`
  (default workdir/eval); returns {'open_loop': {name: ci}, 'closed_loop': {name: ci},
  'closed_loop_idm': {name: ci} (reactive agents), ...}. open_loop=False runs the closed loop
  alone (e.g. on real scenarios: config.eval.closed_loop.source). results.json also records
  the planner's cost weights ('cost_weights': {term: value})."""
  from jaxplan.train.checkpoint import load_trained
  ablations = tuple(ablations or config.eval.ablations)
  for a in ablations:
    check_ablation(a)
  if not (open_loop or closed_loop):
    raise ValueError('nothing to evaluate: both the open and the closed loop are off')
  # the closed-loop scenes first: a bad glob or scenario fails before any model is loaded
  scenes = closed_loop_scenes(config) if closed_loop else []
  out = out or os.path.join(workdir, 'eval')
  os.makedirs(out, exist_ok=True)
  src = pipeline.make_source(config, 'val', progress=progress)
  if model_params is None:
    model, params, step = load_trained(config, workdir, src, checkpoint)
  else:
    (model, params), step = model_params, -1
  # what the planner was given: the learned (or fixed) cost weights, one value per term
  weights = {k: float(v) for k, v in model.weights(params).items()}
  if progress:
    print('cost weights: ' + ', '.join(f'{k} {v:.3g}' for k, v in weights.items()))
  # on the training mesh, as training's validation sees them: the same sharding makes the same
  # programs, which the compilation cache then serves to both
  params = sharding.replicate(params, sharding.make_mesh())
  key = jax.random.key(config.seed + 7)
  res = {'step': step, 'open_loop': {}, 'closed_loop': {}, 'closed_loop_idm': {}, 'speed': {},
         'cost_weights': weights}
  per_sample = {}
  for name in (ablations if open_loop else ()):
    m_model, method, m = resolve(config, model, name)
    fn = ol.make_evaluate_fn(m_model, m, config.eval.ddim_steps, method,
                             config.eval.get('scored_agents', 0))
    t0 = time.perf_counter()
    rows = ol.run_split(fn, params, src, config.eval.batch_size, key, config.eval.max_batches,
                        progress=progress, desc=f'open loop {name}')
    dt = time.perf_counter() - t0
    n = int(sum(r['row_valid'].sum() for r in rows))
    res['speed'][f'open_loop/{name}'] = n / dt
    per_sample[name] = rows
    ol.write_csv(rows, os.path.join(out, f'open_loop_{name}.csv'))
    res['open_loop'][name] = ol.confidence(rows)
  if open_loop:
    table3 = ol.table3(res['open_loop'])
    with open(os.path.join(out, 'open_loop.md'), 'w') as f:
      f.write(f'# Open loop ({len(src)} held-out samples, checkpoint step {step})\n\n' + table3)
    if progress:
      print('\nOpen loop (Table III; mean ± 95% CI)\n' + table3)
  text = ''
  for routes in (config.eval.get('true_draw_routes', ('kept',)) if open_loop else ()):
    truth = true_distribution(config, model, params, src, key, progress, routes)
    if truth is None:
      break
    res[TRUE_DISTRIBUTION[routes]] = truth
    text += f'## {TRUE_DRAWS_TITLE[routes]}\n\n' + dist_lib.table(truth).rstrip('\n') + '\n\n'
  if text:
    with open(os.path.join(out, 'true_distribution.md'), 'w') as f:
      f.write('# The predicted distribution against the true one\n\n' + text)
    if progress:
      print('\nPredicted vs true distribution (mean ± 95% CI)\n' + text)

  episodes = {}
  if closed_loop:
    kinds = ('closed_loop', 'closed_loop_idm')
    parts, speed, episodes, res['scenes'] = closed_loop_runs(config, model, params, key, ablations,
                                                             out, kinds, progress, scenes)
    res.update(parts)
    res['speed'].update(speed)
  res['figures'] = _figures(config, model, params, src if open_loop else [], key, out,
                            episodes, res.get('scenes', []))
  with open(os.path.join(out, 'results.json'), 'w') as f:
    json.dump({k: res[k] for k in ('step', 'cost_weights', 'open_loop', 'closed_loop',
                                   'closed_loop_idm', 'speed', *TRUE_DISTRIBUTION.values())
               if k in res},
              f, indent=1)
  return res


def closed_loop_runs(config, model, params, key, ablations, out: str,
                     kinds=('closed_loop', 'closed_loop_idm'), progress: bool = True,
                     scenes=None):
  """Closed-loop simulations on config's held-out scenes: 'closed_loop' (log replay, the
  ablations in config.eval.closed_loop.ablations) and 'closed_loop_idm' (reactive agents, those
  in .reactive). Writes per-episode JSON and a table per kind to `out`.

  Returns ({kind: {name: ci}}, {'<kind>/<name>': scenes/s}, {name: log-replay episodes}, scenes).
  """
  c = config.eval.closed_loop
  scenes = closed_loop_scenes(config) if scenes is None else scenes
  fcfg = FeatureConfig.from_config(config.data)
  ccfg = cl.ClosedLoopConfig(horizon=c.horizon, off_route=c.off_route,
                             local_map=model.net.cfg.encoder == 'vector',
                             brake_decel=model.planner.max_accel)
  runs = {'closed_loop': (ccfg, c.ablations),
          'closed_loop_idm': (dataclasses.replace(ccfg, agents='idm', idm=IDMConfig(**c.idm)),
                              c.reactive)}
  parts, speed, episodes = {}, {}, {}
  for kind in kinds:
    run_cfg, subset = runs[kind]
    names = [a for a in ablations if a in subset]
    parts[kind] = {}
    for name in names:
      m_model, method, m = resolve(config, model, name)
      gifs = c.get('gifs', 0) if kind == 'closed_loop' else 0
      plan_fn = cl.model_plan_fn(m_model, params, baselines.METHODS[method], key, m,
                                 config.eval.ddim_steps, with_predictions=gifs > 0)
      t0 = time.perf_counter()
      eps = cl.simulate(plan_fn, scenes, fcfg, run_cfg, progress=progress, record=gifs)
      speed[f'{kind}/{name}'] = len(scenes) / (time.perf_counter() - t0)
      if gifs:
        _episode_gifs(scenes, eps[:gifs], name, os.path.join(out, 'gifs'))
      if kind == 'closed_loop':
        episodes[name] = eps
      parts[kind][name] = cl.confidence(eps)
      cl.save_episodes(os.path.join(out, f'{kind}_{name}.json'), eps)
    if not names:
      continue
    agents = 'log replay' if run_cfg.agents == 'log' else 'reactive agents (IDM)'
    table4 = ol.table3(parts[kind], cl.TABLE4)
    with open(os.path.join(out, f'{kind}.md'), 'w') as f:
      source = c.get('source', 'synthetic')
      where = {'synthetic': 'held-out synthetic scenes',
               'risk': f'risk scenes ({c.risk.family}, p = {c.risk.p:g})'}.get(
                   source, f'{source} scenarios from {c.input}')
      f.write(f'# Closed loop ({len(scenes)} {where}, {ccfg.horizon} s, {agents})\n\n'
              + table4)
    if progress:
      print(f'\nClosed loop, {agents} (Table IV; mean ± 95% CI)\n' + table4)
  return parts, speed, episodes, scenes


def _episode_gifs(scenes, episodes, name, folder):
  """<folder>/closed_loop_<name>_<scenario>.gif for each recorded episode."""
  from jaxplan.eval import figures
  os.makedirs(folder, exist_ok=True)
  return [figures.episode_gif(sc, ep, os.path.join(folder, f'closed_loop_{name}_'
                                                   f'{sc.scenario_id}.gif'), title=f'{name}: ')
          for sc, ep in zip(scenes, episodes)]


def rerun_closed_loop(config, workdir: str, kinds, ablations=None, progress: bool = True,
                      out: str = None, model_params=None):
  """Re-runs only the closed-loop `kinds` of a finished evaluation in `out` (default
  workdir/eval; e.g. after a change to the simulator) and merges them into its results.json;
  returns the merged results."""
  from jaxplan.train.checkpoint import load_trained
  out = out or os.path.join(workdir, 'eval')
  with open(os.path.join(out, 'results.json')) as f:
    res = json.load(f)
  if model_params is None:
    model, params, step = load_trained(config, workdir,
                                       pipeline.make_source(config, 'val', progress=False))
  else:
    (model, params), step = model_params, -1
  if step != res['step']:
    raise ValueError(f'{out}: evaluated step {res["step"]}, latest checkpoint {step}: '
                     're-run the whole evaluation')
  ablations = tuple(ablations or res['open_loop'])
  parts, speed, _, _ = closed_loop_runs(config, model, params, jax.random.key(config.seed + 7),
                                        ablations, out, kinds, progress)
  res.update(parts)
  res['speed'].update(speed)
  with open(os.path.join(out, 'results.json'), 'w') as f:
    json.dump(res, f, indent=1)
  return res


def _figures(config, model, params, src, key, out, episodes, scenes):
  from jaxplan.eval import figures
  paths = []
  n = min(config.eval.figures, len(src), config.eval.batch_size)
  if n:
    # the first open-loop batch: `ours`' compiled program of the open loop draws it
    arrays, _ = next(pipeline.eval_batches(src, config.eval.batch_size))
    batch = pipeline.to_batch(arrays)
    o = baselines.jitted_method(model, baselines.ours, config.eval.num_samples,
                                config.eval.ddim_steps)(params, batch, key)
    first = lambda x: np.asarray(x)[:n]
    paths.append(figures.scenario_grid(jax.tree.map(first, batch), first(o.plan),
                                       first(o.predictions),
                                       os.path.join(out, 'fig5_scenarios.png')))
  if episodes and scenes:
    name = 'ours' if 'ours' in episodes else next(iter(episodes))
    paths.append(figures.closed_loop_grid(scenes, episodes[name],
                                          os.path.join(out, f'fig6_closed_loop_{name}.png')))
    paths.append(figures.episode_strip(scenes[0], episodes[name][0],
                                       os.path.join(out, f'closed_loop_strip_{name}.png')))
  return paths
