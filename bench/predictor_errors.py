"""Where a trained predictor's error lives: per agent, by speed at "now", against the truth's own.

  python bench/predictor_errors.py --run DIR [--size full] [--lever joint_relative_af_long] \
      [--seed 0] [--out bench/results/predictor_errors.md]

The run is a finished `bench/predictor_quality.py` lever run (or, with `--lever base`, a
train.py run of configs/<size>.py). On the first window of eval.true_draw_scenes held-out
scenes, each predictor's samples [M, A, T] are scored against the logged future of each
surrounding agent, three ways:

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
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from bench.predictor_quality import lever_config  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.eval import baselines  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402
from jaxplan.train.loop import check_workdir_config  # noqa: E402

SPEEDS = ((0.0, 0.5), (0.5, 5.0), (5.0, 10.0), (10.0, np.inf))   # m/s at the current step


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


def rows_by_speed(name, errors, agent_valid, speed):
  out = []
  for lo, hi in ((0.0, np.inf),) + SPEEDS:
    m = agent_valid & (speed >= lo) & (speed < hi)
    label = 'all' if hi == np.inf and lo == 0.0 else (f'>= {lo:g}' if hi == np.inf
                                                        else f'[{lo:g}, {hi:g})')
    out.append([name, label, int(m.sum())] + [f'{e[m].mean():.2f}' for e in errors])
  return out


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--run', required=True, help='a finished run (its workdir)')
  ap.add_argument('--size', default='full', choices=('default', 'full', 'smoke'))
  ap.add_argument('--lever', default='base', help='the bench/predictor_quality.py lever it ran')
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results',
                                                'predictor_errors.md'))
  args = ap.parse_args()
  cfg = lever_config(args.size, args.lever, args.seed)
  check_workdir_config(cfg, args.run)
  src = pipeline.make_source(cfg, 'val')
  model, params, step = load_trained(cfg, args.run, src)
  e = cfg.eval
  reds = {routes: redraws_lib.val_redraws(cfg, src, routes) for routes in redraws_lib.ROUTES}
  index = reds['kept'].index
  arrays = pipeline.stack([src[int(i)] for i in index])
  future = arrays['future'][:, 1:, :, :2]
  valid = (arrays['future_valid'] & arrays['agents_valid'][:, :, -1:])[:, 1:]
  agent_valid = valid.any(-1)
  speed = np.linalg.norm(arrays['agents'][:, 1:, -1, 3:5], axis=-1)
  horizon = future.shape[2]

  def ours(ddim_steps):
    fn = jax.jit(lambda p, batch, key: baselines.sample_futures(model, p, batch, key,
                                                                e.num_samples, ddim_steps)[1])
    samples = []
    for i, lo in enumerate(range(0, len(index), e.batch_size)):
      take = np.minimum(np.arange(lo, lo + e.batch_size), len(index) - 1)
      batch = pipeline.to_batch(pipeline.stack([src[int(index[j])] for j in take]))
      st = np.asarray(fn(params, batch, jax.random.key(i)))
      samples.append(st[:min(e.batch_size, len(index) - lo)])
    return np.concatenate(samples)

  predictors = {f'ours (M = {e.num_samples} in {e.ddim_steps} DDIM steps, step {step})':
                ours(e.ddim_steps),
                # one step from pure noise: x0_hat at the noisiest level, the denoiser's
                # estimate of the conditional mean (its "mean" column)
                f'ours, one step from pure noise (M = {e.num_samples})': ours(1),
                'CTRV (M = 1)': np.asarray(
                    baselines.ctrv(pipeline.to_batch(arrays), horizon))[:, None]}
  for routes, red in reds.items():
    predictors[f'{red.future.shape[1]} true draws, {routes}'] = np.asarray(red.future)
  rows = []
  for name, st in predictors.items():
    errs = per_agent_errors(st[:, :, 1:, :, :2].astype(np.float64), future, valid)
    rows += rows_by_speed(name, errs, agent_valid, speed)
  text = header('Where the predictor\'s error lives: per agent, by speed') + (
      f'\nRun: `{args.run}` (lever `{args.lever}`, configs/{args.size}, seed {args.seed}). '
      f'The first window of {len(index)} held-out scenes; per-agent ADE (m) against the logged '
      'future of the surrounding agents (the EV left out), averaged over the agents of each '
      'speed class (at the current step). mean: the ADE of the samples\' per-agent mean; '
      'marginal min: each agent\'s best sample; joint min: each agent in the sample best for '
      'the whole scene.\n\n')
  text += table(['predictor', 'speed m/s', 'agents', 'mean', 'marginal min', 'joint min'], rows)
  write(args.out, text)


if __name__ == '__main__':
  main()
