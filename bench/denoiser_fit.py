"""Where a trained predictor's error lives (issue #15): per agent group, on training and held-out
windows, the samples' error next to the denoiser's one-shot x0 from the *true* x0 noised to step k.

  python bench/denoiser_fit.py --run DIR --size default --lever base [--seed 0] \
      [--splits train,val] [--batches 3] [--out bench/results/denoiser_fit.md]

The run is one of bench/predictor_quality.py's (its config is that bench's `lever_config(size,
lever, seed)`; `load_trained` refuses a run trained with another model config). No training.
Columns, per surrounding agent (the EV has its own row), ADE in metres over its valid future steps:
- samples best / mean: the best of M DDIM samples for that agent (a per-agent, marginal
  minADE: lower than the joint minADE the tables report) and the mean of the M samples;
- CTRV: constant turn rate and velocity from the current state;
- x0 at k: the denoiser called once on sqrt(a_k) x0 + sqrt(1 - a_k) noise, x0 the true
  (normalised, CTRV-relative) actions, integrated to positions. A denoiser that had learned the
  identity at negligible noise would score only the random walk of that noise at k = 0 (~0.15 m
  with the cosine schedule's 0.025 per step); at k = K - 1 it predicts from the scene alone
  (the conditional mean).
The second table is the cumulative (state-space) error per action channel in normalised units,
root mean square over time, against the rms of the target itself: which channel the fit misses.
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from bench.predictor_quality import lever_config  # noqa: E402
from jaxplan import diffusion  # noqa: E402
from jaxplan.ctrv import ctrv  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.eval import baselines  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402

STEPS = (0, 20, 50, 99)            # noise levels k of the one-shot x0 (K = 100 diffusion steps)
GROUPS = (('all surrounding agents', None, None), ('vehicles, moving (> 1 m/s)', 1, True),
          ('vehicles, slow (<= 1 m/s)', 1, False), ('pedestrians', 2, None),
          ('cyclists', 3, None))
CHANNELS = ('dx', 'dy', 'dtheta', 'dvx', 'dvy')


def _ade(xy, gt, valid):
  """[B, A] mean displacement over valid steps; xy, gt [B, A, T, 2], valid [B, A, T]."""
  d = np.linalg.norm(xy - gt, axis=-1)
  return (d * valid).sum(-1) / np.maximum(valid.sum(-1), 1)


def collect(model, params, src, batch_size: int, max_batches: int, m: int, ddim_steps: int):
  """Per (window, agent) arrays over the split's first batches."""
  net = model.net
  steps = [k for k in STEPS if k < net.cfg.diffusion_steps]
  # the state-space error of x0: actions are integrated, states (sample_space) are it already
  states_x0 = net.cfg.sample_space == 'states'
  integrate = (lambda e: e) if states_x0 else (lambda e: jnp.cumsum(e, axis=2))

  @jax.jit
  def one_shot(params, batch, key):
    enc = net.encode(params, batch)
    x0, mask = net.targets(batch, enc.anchor)
    outs = []
    for i, k in enumerate(steps):
      ab = jnp.asarray(net.schedule.alpha_bar)[k]
      noise = jax.random.normal(jax.random.fold_in(key, i), x0.shape)
      xh = net.denoise(params, enc, jnp.sqrt(ab) * x0 + jnp.sqrt(1 - ab) * noise,
                       jnp.full((x0.shape[0],), k, jnp.int32))
      states = diffusion.actions_to_states(enc.current, net.to_actions(enc, xh))
      cum = integrate((xh - x0) * mask[..., None])                         # [B, A, T, 5]
      outs.append((states[..., :2], jnp.sqrt((cum ** 2).mean(2))))
    target = jnp.sqrt((integrate(x0) ** 2).mean(2))
    return outs, target, mask.any(-1)

  rows = {}
  add = lambda k, v: rows.setdefault(k, []).append(np.asarray(v))
  for i, (arrays, ok) in enumerate(pipeline.eval_batches(src, batch_size, max_batches)):
    batch = pipeline.to_batch(arrays)
    gt = np.asarray(batch.future[..., :2])
    fv = np.asarray(batch.future_valid)
    _, states = baselines.sample_futures(model, params, batch, jax.random.key(100 + i), m,
                                         ddim_steps)
    s = np.asarray(states[..., :2])                                       # [B, M, A, T, 2]
    d = np.linalg.norm(s - gt[:, None], axis=-1)
    add('samples best', ((d * fv[:, None]).sum(-1) / np.maximum(fv.sum(-1), 1)[:, None]).min(1))
    add('samples mean', _ade(s.mean(1), gt, fv))
    add('CTRV', _ade(np.asarray(ctrv(batch, gt.shape[2], net.cfg.dt))[..., :2], gt, fv))
    outs, target, has = jax.device_get(one_shot(params, batch, jax.random.key(7 + i)))
    for k, (xy, cum) in zip(steps, outs):
      add(f'x0 at k={k}', _ade(xy, gt, fv))
      add(f'cum k={k}', cum)
    add('cum target', target)
    add('type', batch.agents_type)
    add('speed', np.linalg.norm(np.asarray(batch.agents[:, :, -1, 3:5]), axis=-1))
    add('valid', np.asarray(batch.agents_valid[:, :, -1]) & np.asarray(has) & ok[:, None])
  return {k: np.concatenate(v) for k, v in rows.items()}, steps


def tables(r, steps, channels=CHANNELS):
  ade_cols = ['samples best', 'samples mean', 'CTRV'] + [f'x0 at k={k}' for k in steps]
  surrounding = r['valid'].copy()
  surrounding[:, 0] = False
  ev = np.zeros_like(surrounding)
  ev[:, 0] = r['valid'][:, 0]
  out, cum = [], []
  for name, kind, moving in GROUPS + (('EV', 'ev', None),):
    sel = ev if kind == 'ev' else surrounding.copy()
    if kind not in (None, 'ev'):
      sel &= r['type'] == kind
    if moving is not None:
      sel &= (r['speed'] > 1.0) == moving
    if not sel.any():
      continue
    out.append([name, int(sel.sum())] + [f'{r[c][sel].mean():.2f}' for c in ade_cols])
    if kind in (1, 2) and moving is not False:
      for k in ('target',) + tuple(steps):
        key = 'cum target' if k == 'target' else f'cum k={k}'
        cum.append([name, 'the target' if k == 'target' else f'x0 at k={k}']
                   + [f'{v:.2f}' for v in r[key][sel].mean(0)])
  return (table(['agents', 'n'] + [c + ' m' for c in ade_cols], out),
          table(['agents', 'error of', *channels], cum))


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--run', required=True, help='a finished bench/predictor_quality.py run')
  ap.add_argument('--size', default='default', choices=('default', 'full', 'smoke'))
  ap.add_argument('--lever', default='base')
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--splits', default='train,val')
  ap.add_argument('--batches', type=int, default=3, help='batches of eval.batch_size per split')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'denoiser_fit.md'))
  args = ap.parse_args()
  cfg = lever_config(args.size, args.lever, args.seed)
  text = header('Where the predictor\'s error lives: samples against one-shot denoising')
  text += (f'\nRun `{args.run}` (lever {args.lever}, size {args.size}, seed {args.seed}); '
           f'{args.batches} batches of {cfg.eval.batch_size} windows per split, '
           f'M = {cfg.eval.num_samples} samples in {cfg.eval.ddim_steps} DDIM steps.\n')
  for split in args.splits.split(','):
    src = pipeline.make_source(cfg, split, progress=False)
    model, params, step = load_trained(cfg, args.run, src)
    r, steps = collect(model, params, src, cfg.eval.batch_size, args.batches,
                       cfg.eval.num_samples, cfg.eval.ddim_steps)
    states_x0 = cfg.predictor.get('sample_space', 'actions') == 'states'
    ade, cum = tables(r, steps, ('x', 'y', 'theta', 'vx', 'vy') if states_x0 else CHANNELS)
    what = ('Error per state channel (x0 holds states: normalised by state_scale ((t + 1) / T) '
            '** state_scale_power, rms over time)' if states_x0 else
            'Cumulative error per channel (normalised units, rms over time)')
    text += (f'\n## {split} windows (checkpoint step {step})\n\nADE per agent, m:\n\n{ade}\n'
             f'{what}:\n\n' + cum)
  write(args.out, text)


if __name__ == '__main__':
  main()
