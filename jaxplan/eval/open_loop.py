"""Open-loop evaluation: a planning method (jaxplan.eval.baselines) on every sample of a split,
the paper's metrics per sample, means with 95% confidence intervals, a CSV (one row per sample)
and a markdown table shaped like the paper's Table III.

`make_evaluate_fn` runs the method (`baselines.jitted_method`: the sampler and planner programs
every method and the rest of the evaluation share) and then the metrics (`outcome_metrics`) on
every batch of a split.
"""
import csv
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxplan.data import pipeline
from jaxplan.eval import baselines, metrics as M
from jaxplan.model import PlanningModel, ev_state

# Table III of the paper, in its order: (column title, metric key, scale)
TABLE3 = (('Collision %', 'collision', 100.0), ('Drove into %', 'collision_ahead', 100.0),
          ('Avoidable into %', 'drove_into_avoidable', 100.0),
          ('Off-route %', 'off_route', 100.0), ('Reversing %', 'reversing', 100.0),
          ('Acc m/s²', 'acc', 1.0), ('Jerk m/s³', 'jerk', 1.0), ('Lat acc m/s²', 'lat_acc', 1.0),
          ('Lat acc v²κ m/s²', 'lat_acc_curv', 1.0), ('L2@1s m', 'plan_l2_1s', 1.0), ('L2@3s m', 'plan_l2_3s', 1.0),
          ('L2@5s m', 'plan_l2_5s', 1.0), ('minADE m', 'min_ade', 1.0),
          ('minFDE m', 'min_fde', 1.0))


def evaluate_batch(model: PlanningModel, params, batch, key, *, num_samples: int,
                   ddim_steps: int, method: str = 'ours'):
  """Per-sample metrics of one batch: dict name -> [B], each with a '<name>_valid' mask."""
  out = baselines.METHODS[method](model, params, batch, key, num_samples, ddim_steps)
  return outcome_metrics(out, batch, model.planner.dt, model.planner.max_accel)


def outcome_metrics(out: baselines.Outcome, batch, dt: float, max_accel: float) -> dict:
  """The metrics of a method's Outcome on its batch: dict name -> [B], each with a
  '<name>_valid' mask. dt: the planner's step (s); max_accel: its braking bound (m/s^2) for
  the avoidable-collision test."""
  plan = out.plan
  ev_gt, ev_ok = batch.future[:, 0], batch.future_valid[:, 0]
  sa_valid = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
  res = {}

  def put(name, value, valid):
    res[name], res[name + '_valid'] = value.astype(jnp.float32), valid

  every = jnp.ones(plan.shape[0], bool)
  # a scene the planner could not plan for (non-finite input of a valid entity, degenerate
  # route) counts as a collision: never as collision-free
  failed = jnp.zeros_like(every) if out.ok is None else ~out.ok
  hit, first = M.collision(plan, batch.agents_size[:, 0], batch.future[:, 1:],
                           batch.agents_size[:, 1:], sa_valid, 'box')
  put('collision', hit | failed, every)
  put('collision_step', first, every)
  put('collision_ahead', failed | M.collision_ahead(
      plan, batch.agents_size[:, 0], batch.future[:, 1:], batch.agents_size[:, 1:], sa_valid),
      every)
  put('drove_into_avoidable', failed | M.drove_into_avoidable(
      plan, ev_state(batch), batch.agents_size[:, 0], batch.future[:, 1:],
      batch.agents_size[:, 1:], sa_valid, dt, max_accel), every)
  put('planner_failed', failed, every)
  put('collision_circle', M.collision(plan, batch.agents_size[:, 0], batch.future[:, 1:],
                                      batch.agents_size[:, 1:], sa_valid, 'circle')[0], every)
  put('off_route', M.off_route(plan[..., :2], batch.route), every)
  for k, (v, ok) in M.dynamics(plan, jnp.ones_like(ev_ok), dt).items():
    put(k, v, ok)
  # from the current pose (the EV frame's origin) through the plan
  start = jnp.zeros_like(plan[:, :1, :3])
  vmin, ok = M.min_speed(jnp.concatenate([start, plan[..., :3]], 1),
                         jnp.ones((plan.shape[0], plan.shape[1] + 1), bool), dt)
  put('min_speed', vmin, ok)
  put('reversing', vmin < M.REVERSING_SPEED, ok)
  for k, (v, ok) in M.dynamics(ev_gt, ev_ok, dt).items():
    put('human_' + k, v, ok)
  for k, (v, ok) in M.planning_l2(plan[..., :2], ev_gt[..., :2], ev_ok).items():
    put(f'plan_l2_{k}', v, ok)
  if out.predictions is not None:
    ade, fde, ok = M.min_ade_fde(out.predictions[:, :, 1:, :, :2], batch.future[:, 1:, :, :2],
                                 sa_valid)
    put('min_ade', ade, ok)
    put('min_fde', fde, ok)
    put('val_loss', ade + res['plan_l2_mean'], ok & res['plan_l2_mean_valid'])
    put('diversity', M.sample_diversity(out.predictions[:, :, 1:, :, :2], sa_valid[..., -1]),
        every)
  put('converged', out.converged, every)
  return res


@functools.lru_cache(maxsize=16)
def _jitted_metrics(dt: float, max_accel: float):
  return jax.jit(functools.partial(outcome_metrics, dt=dt, max_accel=max_accel))


@functools.lru_cache(maxsize=64)
def make_evaluate_fn(model: PlanningModel, num_samples: int, ddim_steps: int,
                     method: str = 'ours', scored_agents: int = 0):
  """(params, batch, key) -> `evaluate_batch`'s metrics: the method's shared compiled program
  (`baselines.jitted_method`), then the jitted metrics; cached per (model, M, steps, method,
  scored_agents), so repeated evaluations in one process (seeds, splits, real data) compile
  once. scored_agents > 0: the metrics score only the EV and its nearest scored_agents agents
  (`metrics.scored`; eval.scored_agents); the method still sees every agent."""
  if method not in baselines.METHODS:
    raise ValueError(f'unknown method {method!r}; known: {sorted(baselines.METHODS)}')
  run = baselines.jitted_method(model, baselines.METHODS[method], num_samples, ddim_steps)
  metrics = _jitted_metrics(model.planner.dt, model.planner.max_accel)

  def evaluate(params, batch, key):
    return metrics(run(params, batch, key), M.scored(batch, scored_agents))
  return evaluate


def run_split(eval_fn, params, source, batch_size: int, key, max_batches: int = -1,
              progress: bool = False, desc: str = 'open loop'):
  """Per-sample metrics over a split: list of per-batch dicts (numpy) with 'row_valid'."""
  outs = []
  nb = -(-len(source) // batch_size)
  nb = min(nb, max_batches) if max_batches > 0 else nb
  for i, (arrays, valid) in enumerate(tqdm(pipeline.eval_batches(source, batch_size, max_batches),
                                           total=nb, desc=desc, disable=not progress)):
    o = jax.device_get(eval_fn(params, pipeline.to_batch(arrays), jax.random.fold_in(key, i)))
    outs.append({**o, 'row_valid': valid})
  return outs


def _names(per_sample):
  return [k for k in per_sample[0] if not k.endswith('_valid')]


def _column(per_sample, k):
  v = np.concatenate([np.asarray(p[k]) for p in per_sample])
  ok = np.concatenate([np.asarray(p[k + '_valid']) & np.asarray(p['row_valid'])
                       for p in per_sample])
  return v[ok]


def aggregate(per_sample: list) -> dict:
  """Means over valid samples of a list of per-batch outputs (each with a 'row_valid' mask)."""
  out = {}
  for k in _names(per_sample):
    v = _column(per_sample, k)
    out[k] = float(v.mean()) if v.size else float('nan')
  return out


def confidence(per_sample: list) -> dict:
  """name -> (mean, 95% half-width, n): normal approximation, 1.96 * sd / sqrt(n)."""
  out = {}
  for k in _names(per_sample):
    v = _column(per_sample, k).astype(np.float64)
    n = v.size
    sd = v.std(ddof=1) if n > 1 else float('nan')
    out[k] = (float(v.mean()) if n else float('nan'), 1.96 * sd / np.sqrt(max(n, 1)), n)
  return out


def write_csv(per_sample: list, path: str):
  """One row per sample (padding rows dropped), NaN where a metric is not defined."""
  names = _names(per_sample)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'w', newline='') as f:
    w = csv.writer(f)
    w.writerow(['sample'] + names)
    idx = 0
    for p in per_sample:
      for r in np.where(p['row_valid'])[0]:
        w.writerow([idx] + [repr(float(p[k][r])) if p[k + '_valid'][r] else 'nan'
                            for k in names])
        idx += 1


def table3(results: dict, columns=TABLE3) -> str:
  """Markdown table: one row per method, 'mean ± 95% CI' per column. results: method ->
  confidence() dict."""
  head = '| Method | ' + ' | '.join(c[0] for c in columns) + ' | n |\n'
  head += '|---' * (len(columns) + 2) + '|\n'
  rows = ''
  for name, ci in results.items():
    cells = []
    for _, key, scale in columns:
      if key in ci and ci[key][2]:
        m, h, _ = ci[key]
        cells.append(f'{m * scale:.2f} ± {h * scale:.2f}')
      else:
        cells.append('–')
    n = max((ci[k][2] for k in ci), default=0)
    rows += f'| {name} | ' + ' | '.join(cells) + f' | {n} |\n'
  return head + rows
