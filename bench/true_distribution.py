"""The predicted distribution against the true one, on held-out synthetic windows:

  python bench/true_distribution.py --trained runs/synthetic [--draws 10] [--scenes 40]

Rows: the trained model's M samples (DDIM, the evaluation setting), constant turn rate and
velocity (one point prediction, M = 1), and two references from the truth itself: one true draw
as a point prediction, and J - 1 true draws as samples, both scored against the other draws (the
best any predictor can do, up to J). Coverage / precision / diversity / energy score as in
`jaxplan.eval.distribution`; writes bench/results/true_distribution.md.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from configs import synthetic as synthetic_config  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.eval import baselines, distribution as D, metrics as M, open_loop as ol  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402


def _rows(name_to_fn, src, red, batch_size):
  """name -> confidence dict, fn(batch, draws, valid, key) -> metrics dict of [B] arrays."""
  out = {}
  for name, fn in name_to_fn.items():
    per = []
    n = len(red.index)
    for i, lo in enumerate(range(0, n, batch_size)):
      take = np.minimum(np.arange(lo, lo + batch_size), n - 1)
      batch = pipeline.to_batch(pipeline.stack([src[int(red.index[j])] for j in take]))
      o = jax.device_get(fn(batch, red.future[take], red.future_valid[take],
                            jax.random.key(i)))
      per.append({**o, 'row_valid': np.arange(lo, lo + batch_size) < n})
    ci = ol.confidence(per)
    ci['diversity_ratio'] = (D.diversity_ratio({k: v[0] for k, v in ci.items()}), float('nan'),
                             ci['diversity_true'][2])
    out[name] = ci
  return out


def _scored(states, draws, draws_valid, batch):
  """states [B, M, A, T, >=2] against draws [B, J, A, T, >=2]: open_loop-style dict."""
  now = batch.agents_valid[:, None, 1:, -1:]
  m = D.distribution_metrics(states[:, :, 1:, :, :2], draws[:, :, 1:, :, :2],
                             draws_valid[:, :, 1:] & now)
  res = {}
  for k, (v, ok) in m.items():
    res[k], res[k + '_valid'] = v, ok
  return res


@jax.jit
def score_halves(batch, draws, valid, key):
  """The first half of the true draws as the samples, the other half as the truth (`_rows`'
  fn): the reference the truth sets for any predictor, up to J / 2 draws."""
  half = draws.shape[1] // 2
  return _scored(draws[:, :half], draws[:, half:], valid[:, half:], batch)


def cells(ci) -> list:
  """The D.TABLE cells of one `_rows` entry: 'mean ± half-width' in the table's units."""
  out = []
  for _, k, scale in D.TABLE:
    mean, half, _ = ci[k]
    out.append(f'{mean * scale:.2f}' + ('' if half != half else f' ± {half * scale:.2f}'))
  return out


def log_floors(src, red, m: int) -> dict:
  """name -> (minADE, minFDE, windows) of one true draw and of the best of m draws against
  the logged future of the same windows."""
  arrays = pipeline.stack([src[int(i)] for i in red.index])
  fut = jnp.asarray(arrays['future'][:, 1:, :, :2])
  fv = jnp.asarray(arrays['future_valid'][:, 1:] & arrays['agents_valid'][:, 1:, -1:])
  out = {}
  for name, k in (('one true draw (M = 1)', 1),
                  (f'best of {min(m, red.future.shape[1])} true draws', m)):
    ade, fde, ok = jax.device_get(M.min_ade_fde(jnp.asarray(red.future[:, :k, 1:, :, :2]), fut,
                                                fv))
    out[name] = (float(ade[ok].mean()), float(fde[ok].mean()), int(ok.sum()))
  return out


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--trained', default=os.path.join(ROOT, 'runs', 'synthetic'))
  ap.add_argument('--draws', type=int, default=10)
  ap.add_argument('--scenes', type=int, default=40)
  ap.add_argument('--routes', default='kept', choices=redraws_lib.ROUTES,
                  help="'redrawn': the hidden junction choices drawn again (jaxplan.data.redraws)")
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'true_distribution.md'))
  args = ap.parse_args()
  config = synthetic_config.get_config()       # the run's config, with the run's seed
  run_cfg = os.path.join(args.trained, 'config.json')
  if os.path.exists(run_cfg):
    with open(run_cfg) as f:
      config.seed = int(json.load(f)['seed'])
  src = pipeline.make_source(config, 'val')
  if not os.path.isdir(os.path.join(args.trained, 'checkpoints')):
    print(f'{args.trained}: no trained run; training configs/synthetic.py there (~10-70 min)')
    subprocess.run([sys.executable, 'train.py', '--config', 'configs/synthetic.py',
                    '--workdir', args.trained], cwd=ROOT, check=True)
  t0 = time.time()
  red = redraws_lib.split_redraws(config, 'val', src.directory, args.scenes, args.draws,
                                  workers=config.input.workers, routes=args.routes)
  redraws_lib.check_against_source(red, src)
  gen_s = time.time() - t0
  model, params, step = load_trained(config, args.trained, src)
  e = config.eval
  horizon = red.future.shape[3]

  @jax.jit
  def ours_jit(p, batch, draws, valid, key):     # params as an argument (nnx: not a constant)
    _, states = baselines.sample_futures(model, p, batch, key, e.num_samples, e.ddim_steps)
    return _scored(states, draws, valid, batch)

  def ours(batch, draws, valid, key):
    return ours_jit(params, batch, draws, valid, key)

  @jax.jit
  def ctrv(batch, draws, valid, key):
    return _scored(baselines.ctrv(batch, horizon)[:, None], draws, valid, batch)

  @jax.jit
  def one_draw(batch, draws, valid, key):        # draw 0 predicts, draws 1.. are the truth
    return _scored(draws[:, :1], draws[:, 1:], valid[:, 1:], batch)

  rows = _rows({f'ours (M = {e.num_samples} DDIM samples)': ours, 'CTRV (M = 1)': ctrv,
                'one true draw (M = 1)': one_draw,
                f'{args.draws // 2} true draws (vs the other {args.draws - args.draws // 2})':
                score_halves}, src, red, e.batch_size)
  floors = log_floors(src, red, e.num_samples)
  commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
  cpu = platform.processor() or platform.machine()
  try:
    cpu = next(l.split(':', 1)[1].strip() for l in open('/proc/cpuinfo') if 'model name' in l)
  except (OSError, StopIteration):
    pass
  lines = ['# The predicted distribution against the true one', '',
           f'- command: `python bench/true_distribution.py --trained {args.trained} --draws '
           f'{args.draws} --scenes {args.scenes} --routes {args.routes}`',
           f'- machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, '
           f'jax {jax.__version__} ({jax.default_backend()})',
           f'- date: {time.strftime("%Y-%m-%d")}, commit {commit}; trained run at step {step}; '
           f'{args.draws} true draws of {len(red.index)} held-out windows generated in '
           f'{gen_s:.0f} s (cached)', '',
           'Each window is the first of a held-out scene (the generator\'s "now"); the true '
           'draws re-draw every decision after it from the same past (routes '
           f'{args.routes!r}: see jaxplan/data/redraws.py). The reference rows '
           'score part of the true draws against the others: with fewer true draws in the '
           'truth than the model is scored against, they are a slightly pessimistic floor.', '',
           '| predictor | ' + ' | '.join(t for t, _, _ in D.TABLE) + ' | windows |',
           '|---|' + '---|' * (len(D.TABLE) + 1)]
  for name, ci in rows.items():
    lines.append(f'| {name} | ' + ' | '.join(cells(ci)) + f' | {ci["energy_score"][2]} |')
  lines += ['', 'The true draws as predictions of the log (joint minADE / minFDE over the '
            'surrounding agents, as the open-loop tables score a predictor):', '',
            '| predictor | minADE m | minFDE m | windows |', '|---|---|---|---|']
  lines += [f'| {name} | {a:.2f} | {f:.2f} | {n} |' for name, (a, f, n) in floors.items()]
  text = '\n'.join(lines) + '\n'
  with open(args.out, 'w') as f:
    f.write(text)
  print(text)


if __name__ == '__main__':
  main()
