"""Where a trained predictor's error lives: per agent, by speed at "now", against the truth's own;
where its coverage is lost, by how far the truth spreads; where its precision is lost, by speed,
along the path and across it.

  python bench/predictor_errors.py --runs DIR[,DIR...] [--size full] \
      [--lever joint_relative_af_long] [--out bench/results/predictor_errors.md]

The runs are finished `bench/predictor_quality.py` runs of one lever, one per seed (or, with
`--lever base` / `joint`, train.py runs of configs/<size>.py; their seeds from config.json).
On the first window of eval.true_draw_scenes held-out scenes, each predictor's samples
[M, A, T] are scored against the logged future of each surrounding agent, three ways:

- mean: the ADE of the samples' per-agent mean (a point prediction; for the true draws, the
  conditional mean of the future, up to J),
- marginal min: the ADE of each agent's best sample, chosen per agent;
- joint min: the ADE of each agent in the one sample best for the whole scene (joint minADE's
  choice; its mean over agents is what joint minADE averages, up to the per-scene weighting).

Predictors: the run's M DDIM samples, CTRV (M = 1), and the true re-draws of each kind
(`jaxplan.data.redraws.ROUTES`) as samples, J of them. The gap between "mean" and the true
draws' mean says how far the predictor is from knowing the future's centre; the gap between
"marginal" and "joint" what the joint choice costs.
"""
import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import across_seeds, fmt, header, table, write  # noqa: E402
from bench.predictor_quality import CONFIG_NAME, lever_config  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.eval import baselines, distribution as D, metrics as M  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402
from jaxplan.train.loop import check_workdir_config  # noqa: E402

SPEEDS = ((0.0, 0.5), (0.5, 5.0), (5.0, 10.0), (10.0, np.inf))   # m/s at the current step
# how far an agent's true endpoints spread (m: the largest distance of a draw's endpoint from the
# draws' mean endpoint): nearly fixed by the past, a few metres, separate modes
SPREADS = ((0.0, 1.0), (1.0, 3.0), (3.0, np.inf))


def _classes(edges, unit: str = ''):
  """[(label, lo, hi)]: 'all' first, then one per (lo, hi) of `edges` ('[lo, hi)' or '>= lo',
  with `unit` after)."""
  out = [('all', 0.0, np.inf)]
  for lo, hi in edges:
    out.append((f'>= {lo:g}{unit}' if hi == np.inf else f'[{lo:g}, {hi:g}){unit}', lo, hi))
  return out


def per_agent_errors(samples, future, valid):
  """samples [B, M, A, T, 2], future [B, A, T, 2], valid [B, A, T] ->
  (mean, marginal, joint) per-agent ADEs, each [B, A] (agents with no valid step: 0)."""
  v = valid.astype(np.float64)
  steps = np.maximum(v.sum(-1), 1.0)                                      # [B, A]
  err = np.linalg.norm(samples - future[:, None], axis=-1)                # [B, M, A, T]
  ade = (err * v[:, None]).sum(-1) / steps[:, None]                       # [B, M, A]
  mean = (np.linalg.norm(samples.mean(1) - future, axis=-1) * v).sum(-1) / steps
  scene = (ade * steps[:, None]).sum(-1) / np.maximum(steps.sum(-1), 1.0)[:, None]   # [B, M]
  joint = np.take_along_axis(ade, scene.argmin(1)[:, None, None], 1)[:, 0]
  return mean, ade.min(1), joint


def coverage_by_spread(samples_end, draws_end, ok, threshold: float = D.THRESHOLD) -> dict:
  """Endpoint coverage (jaxplan.eval.distribution's: a (draw, agent) pair is covered when some
  sample's endpoint of that agent lies within `threshold` m of the draw's) split by how far the
  agent's true endpoints spread (SPREADS).

  Args: samples_end [B, M, N, 2], draws_end [B, J, N, 2], ok [B, J, N] (the agent valid at the
    draw's final step). Returns {class: (coverage, share of the pairs, mean distance from a pair's
    endpoint to the nearest sample's, m)}, 'all' first; a class with no pair: nans.
  """
  okf = ok.astype(np.float64)
  mean = (draws_end * okf[..., None]).sum(1) / np.maximum(okf.sum(1), 1.0)[..., None]   # [B, N, 2]
  spread = np.where(ok, np.linalg.norm(draws_end - mean[:, None], axis=-1), 0.0).max(1)  # [B, N]
  near = np.linalg.norm(draws_end[:, :, None] - samples_end[:, None], axis=-1).min(2)   # [B, J, N]
  out = {}
  for label, lo, hi in _classes(SPREADS, ' m'):
    m = ok & ((spread >= lo) & (spread < hi))[:, None]
    n = int(m.sum())
    out[label] = ((float((near[m] < threshold).mean()), n / max(int(ok.sum()), 1),
                   float(near[m].mean())) if n else (np.nan, 0.0, np.nan))
  return out


def precision_by_speed(samples_end, draws_end, ok, speed, threshold: float = D.THRESHOLD) -> dict:
  """Endpoint precision (jaxplan.eval.distribution's: a (sample, agent) pair is precise when its
  endpoint lies within `threshold` m of the agent's endpoint in some valid true draw) split by the
  agent's speed at the current step (SPEEDS), and the pair's error to that nearest draw split
  along and across the draw's final heading.

  Args: samples_end [B, M, N, 2], draws_end [B, J, N, 3] (x, y, heading), ok [B, J, N] (the agent
    valid at the draw's final step), speed [B, N] (m/s). Only agents valid in some draw count.
    Returns {class: (precision, share of the pairs, mean distance to the nearest draw, mean
    |along|, mean |across|, m)}, 'all' first; a class with no pair: nans.
  """
  diff = samples_end[:, None] - draws_end[:, :, None, :, :2]                   # [B, J, M, N, 2]
  dist = np.where(ok[:, :, None], np.linalg.norm(diff, axis=-1), np.inf)       # [B, J, M, N]
  nearest = dist.argmin(1)[:, None]                                            # [B, 1, M, N]
  d = np.take_along_axis(diff, nearest[..., None], 1)[:, 0]                    # [B, M, N, 2]
  heading = np.take_along_axis(np.broadcast_to(draws_end[:, :, None, :, 2], dist.shape),
                               nearest, 1)[:, 0]                               # [B, M, N]
  c, s = np.cos(heading), np.sin(heading)
  along, across = np.abs(d[..., 0] * c + d[..., 1] * s), np.abs(d[..., 1] * c - d[..., 0] * s)
  near = dist.min(1)                                                           # [B, M, N]
  agent = np.broadcast_to(ok.any(1)[:, None], near.shape)
  out = {}
  for label, lo, hi in _classes(SPEEDS):
    m = agent & ((speed >= lo) & (speed < hi))[:, None]
    n = int(m.sum())
    out[label] = ((float((near[m] < threshold).mean()), n / max(int(agent.sum()), 1),
                   float(near[m].mean()), float(along[m].mean()), float(across[m].mean()))
                  if n else (np.nan, 0.0, np.nan, np.nan, np.nan))
  return out


def by_speed(errors, agent_valid, speed) -> dict:
  """(mean, marginal, joint) per-agent ADEs [B, A] each -> {speed class: (3 means, agents)}."""
  out = {}
  for label, lo, hi in _classes(SPEEDS):
    m = agent_valid & (speed >= lo) & (speed < hi)
    out[label] = (tuple(float(e[m].mean()) for e in errors), int(m.sum()))
  return out


def _by_class_table(per_seed: dict, title: str) -> str:
  """{seed: {kind of draw: {class: tuple of numbers}}} -> a markdown table, a row per kind of
  draw and a column per class (`title` formatted with it), each cell the tuple's mean ±
  t-interval over the seeds, joined by ' / '."""
  first = per_seed[next(iter(per_seed))]
  labels = list(first[next(iter(first))])
  rows = []
  for routes in first:
    cells = []
    for c in labels:
      vals = np.array([per_seed[s][routes][c] for s in per_seed])          # [seeds, values]
      cells.append(' / '.join(fmt(*across_seeds(vals[:, q])[:2]) for q in range(vals.shape[1])))
    rows.append([routes] + cells)
  return table(['true draws'] + [title.format(c) for c in labels], rows)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--runs', required=True,
                  help='comma-separated finished runs (workdirs) of the same lever, one per seed')
  ap.add_argument('--size', default='full', choices=('default', 'full', 'smoke'))
  ap.add_argument('--lever', default='base', help='the bench/predictor_quality.py lever they ran')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results',
                                                'predictor_errors.md'))
  args = ap.parse_args(argv)
  runs = args.runs.split(',')
  ours, one_step, coverage, precision = {}, {}, {}, {}
  for run in runs:
    with open(os.path.join(run, 'config.json')) as f:
      seed = int(json.load(f)['seed'])
    cfg = lever_config(args.size, args.lever, seed)
    check_workdir_config(cfg, run)
    src = pipeline.make_source(cfg, 'val')
    model, params, step = load_trained(cfg, run, src)
    e = cfg.eval
    reds = {routes: redraws_lib.val_redraws(cfg, src, routes) for routes in redraws_lib.ROUTES}
    index = reds['kept'].index
    arrays = pipeline.stack([src[int(i)] for i in index])
    # a run observing more agents is scored on the nearest ones (eval.scored_agents), as its
    # validation is: the agents after them count as absent here (the model still sees them)
    kept = M.scored(pipeline.to_batch(arrays), e.get('scored_agents', 0))
    arrays = {**arrays, 'agents_valid': np.asarray(kept.agents_valid),
              'future_valid': np.asarray(kept.future_valid)}
    future = arrays['future'][:, 1:, :, :2]
    valid = (arrays['future_valid'] & arrays['agents_valid'][:, :, -1:])[:, 1:]
    agent_valid = valid.any(-1)
    speed = np.linalg.norm(arrays['agents'][:, 1:, -1, 3:5], axis=-1)

    def scored(states):
      errs = per_agent_errors(states[:, :, 1:, :, :2].astype(np.float64), future, valid)
      return by_speed(errs, agent_valid, speed)

    def sample(ddim_steps):
      fn = jax.jit(lambda p, batch, key: baselines.sample_futures(
          model, p, batch, key, e.num_samples, ddim_steps)[1])
      out = []
      for i, lo in enumerate(range(0, len(index), e.batch_size)):
        take = np.minimum(np.arange(lo, lo + e.batch_size), len(index) - 1)
        batch = pipeline.to_batch(pipeline.stack([src[int(index[j])] for j in take]))
        out.append(np.asarray(fn(params, batch, jax.random.key(i)))[:min(e.batch_size,
                                                                          len(index) - lo)])
      return np.concatenate(out)

    states = sample(e.ddim_steps)
    ours[seed] = scored(states)
    now = arrays['agents_valid'][:, None, 1:, -1]
    coverage[seed] = {routes: coverage_by_spread(
        states[:, :, 1:, -1, :2].astype(np.float64), red.future[:, :, 1:, -1, :2],
        red.future_valid[:, :, 1:, -1] & now) for routes, red in reds.items()}
    precision[seed] = {routes: precision_by_speed(
        states[:, :, 1:, -1, :2].astype(np.float64), red.future[:, :, 1:, -1, :3],
        red.future_valid[:, :, 1:, -1] & now, speed) for routes, red in reds.items()}
    # one step from pure noise: x0_hat at the noisiest level, the denoiser's estimate of the
    # conditional mean (its "mean" column)
    one_step[seed] = scored(sample(1))
  rows = {f'ours: M = {e.num_samples} in {e.ddim_steps} DDIM steps (step {step})': ours,
          f'ours: one step from pure noise (M = {e.num_samples})': one_step,
          'CTRV (M = 1)': {0: scored(np.asarray(baselines.ctrv(pipeline.to_batch(arrays),
                                                               future.shape[2]))[:, None])}}
  for routes, red in reds.items():
    rows[f'{red.future.shape[1]} true draws, {routes}'] = {0: scored(np.asarray(red.future))}
  classes = list(next(iter(ours.values())))
  counts = next(iter(ours.values()))
  table_rows = []
  for name, per_seed in rows.items():
    cells = []
    for c in classes:
      vals = np.array([per_seed[s][c][0] for s in per_seed])            # [seeds, 3]
      cells.append(' / '.join(fmt(*across_seeds(vals[:, q])[:2]) for q in range(3)))
    table_rows.append([name] + cells)
  text = header('Where the predictor\'s error lives: per agent, by speed') + (
      f'\nRuns: {", ".join(f"`{r}`" for r in runs)} (lever `{args.lever}` of '
      f'{CONFIG_NAME[args.size]}; '
      f'seeds {sorted(ours)}, mean ± t-interval over them). The first window of {len(index)} '
      'held-out scenes. Each cell: per-agent ADE (m) against the logged future of the '
      'surrounding agents (the EV left out), averaged over the agents of the speed class (at '
      'the current step), three ways: **mean** (the ADE of the samples\' per-agent mean, a point '
      'prediction; for the true draws, the future\'s conditional mean up to J) / **marginal '
      'min** (each agent\'s best sample) / **joint min** (each agent in the one sample best for '
      'the whole scene, the choice joint minADE makes).\n\n')
  text += table(['predictor'] + [f'{c} m/s ({counts[c][1]} agents)' for c in classes],
                table_rows)
  text += ('\nWhere the coverage is lost: the same samples\' endpoint coverage (2 m) against each '
           'kind of true draw, the (draw, agent) pairs split by how far the agent\'s true '
           'endpoints spread (the largest distance of a draw\'s from their mean). Each cell: '
           'coverage / share of the pairs / mean distance to the nearest sample (m).\n\n')
  text += _by_class_table(coverage, 'spread {}')
  text += ('\nWhere the precision is lost: the same samples\' endpoint precision (2 m) against each '
           'kind of true draw, the (sample, agent) pairs split by the agent\'s speed at the '
           'current step. Each cell: precision / share of the pairs / mean distance to the nearest '
           'true draw\'s endpoint / its part along / across that draw\'s final heading (m).\n\n')
  text += _by_class_table(precision, '{} m/s')
  write(args.out, text)
  return rows


if __name__ == '__main__':
  main()
