"""How a trained model is sampled, one setting at a time, on the held-out synthetic split:

  python bench/sampler_sweep.py --run DIR[,DIR...] [--config configs/synthetic.py | --lever L] \
      [--settings 20,0,1 50,0,1 20,1,1] [--out bench/results/sampler_sweep.md]

A setting is `ddim_steps,eta,temperature[,guidance]` (predictor.eta: DDIM stochasticity;
temperature: the initial-noise scale; guidance: predictor.guidance, classifier-free guidance of a
run trained with predictor.cond_dropout > 0, 0 when left out). No training: the run's final
checkpoint, M = eval.num_samples samples.
Columns: joint minADE / minFDE over every held-out window against the log, and coverage,
precision, diversity ratio and energy score against both kinds of true draw
(`jaxplan.data.redraws.ROUTES`) on the first window of eval.true_draw_scenes scenes; the same key
for every setting.
"""
import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import across_seeds, fmt, header, table, write  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.eval import baselines, distribution as D, metrics as M  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402
from jaxplan.train.loop import check_workdir_config  # noqa: E402

KEYS = ('coverage', 'precision', 'ratio', 'energy_score')


def _config(path: str, run: str):
  import importlib.util
  import json
  spec = importlib.util.spec_from_file_location('cfg', os.path.join(ROOT, path))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  c = mod.get_config()
  with open(os.path.join(run, 'config.json')) as f:
    saved = json.load(f)
  c.seed = saved['seed']                        # the run's seed (checked with the model keys)
  check_workdir_config(c, run)
  return c


def evaluate_setting(cfg, run, src, reds, batches, steps: int, eta: float, temperature: float,
                     guidance: float = 0.0):
  """{'min_ade', 'min_fde', (routes, key): value} of one sampling setting."""
  cfg.predictor.eta, cfg.predictor.temperature = eta, temperature
  cfg.predictor.guidance = guidance
  model, params, _ = load_trained(cfg, run, src)
  m = cfg.eval.num_samples

  @jax.jit
  def sample(params, batch, key):
    return baselines.sample_futures(model, params, batch, key, m, steps)[1]

  out = {}
  ades, fdes = [], []
  for i, b in enumerate(batches):
    st = sample(params, b, jax.random.key(100 + i))
    a, f, ok = jax.device_get(M.min_ade_fde(st[:, :, 1:, :, :2], b.future[:, 1:, :, :2],
                                            b.future_valid[:, 1:] & b.agents_valid[:, 1:, -1:]))
    ades.append(a[ok])
    fdes.append(f[ok])
  out['min_ade'], out['min_fde'] = (float(np.concatenate(ades).mean()),
                                    float(np.concatenate(fdes).mean()))
  for routes, red in reds.items():
    batch = pipeline.to_batch(pipeline.stack([src[int(i)] for i in red.index]))
    st = sample(params, batch, jax.random.key(0))
    res = jax.device_get(D.sample_metrics(st, batch, jnp.asarray(red.future),
                                          jnp.asarray(red.future_valid)))
    mean = {k: float(res[k][res[k + '_valid']].mean()) for k in res if not k.endswith('_valid')}
    mean['ratio'] = D.diversity_ratio(mean)
    out.update({(routes, k): mean[k] for k in KEYS})
  return out


def parse_setting(text: str):
  """'steps,eta,temperature[,guidance]' -> (steps, eta, temperature, guidance)."""
  parts = text.split(',')
  if len(parts) not in (3, 4):
    raise ValueError(f'sampler setting {text!r}: want ddim_steps,eta,temperature[,guidance]')
  return (int(parts[0]),) + tuple(float(x) for x in parts[1:]) + ((0.0,) if len(parts) == 3
                                                                   else ())


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--run', required=True,
                  help='finished training runs (workdirs), comma-separated: one per seed')
  ap.add_argument('--config', default='configs/synthetic.py')
  ap.add_argument('--lever', default=None,
                  help='runs of this bench/predictor_quality.py lever (configs/<--size>.py '
                       'with its overrides) instead of --config as it is')
  ap.add_argument('--size', default='full', choices=('default', 'full', 'smoke'))
  ap.add_argument('--settings', nargs='+', default=['20,0,1', '50,0,1', '20,0.5,1', '20,1,1',
                                                     '100,1,1', '20,0,0.6'])
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'sampler_sweep.md'))
  args = ap.parse_args(argv)
  runs = args.run.split(',')
  per_run = []                                  # per run: {setting: metrics}
  for run in runs:
    if args.lever:
      from bench.predictor_quality import CONFIG_NAME, lever_config
      with open(os.path.join(run, 'config.json')) as f:
        cfg = lever_config(args.size, args.lever, int(json.load(f)['seed']))
      check_workdir_config(cfg, run)
    else:
      cfg = _config(args.config, run)
    e = cfg.eval
    src = pipeline.make_source(cfg, 'val')
    reds = {routes: redraws_lib.val_redraws(cfg, src, routes) for routes in redraws_lib.ROUTES}
    batches = [pipeline.to_batch(a) for a, _ in pipeline.eval_batches(src, e.batch_size, -1)]
    out = {}
    for s in args.settings:
      steps, eta, temp, guidance = parse_setting(s)
      out[s] = evaluate_setting(cfg, run, src, reds, batches, steps, eta, temp, guidance)
      print(run, s, out[s], flush=True)
    per_run.append(out)
  rows = []
  names = ['min_ade', 'min_fde'] + [(routes, k) for routes in reds for k in KEYS]
  for s in args.settings:
    cell = lambda n: fmt(*across_seeds([r[s][n] for r in per_run])[:2])
    rows.append([f'{v:g}' for v in parse_setting(s)] + [cell(n) for n in names])
  what = (f'lever `{args.lever}` of {CONFIG_NAME[args.size]}' if args.lever
          else f'config `{args.config}`')
  text = header('Sampling a trained model: DDIM steps, eta, temperature, guidance')
  text += (f'Runs {", ".join(f"`{r}`" for r in runs)} ({what}; mean ± t-interval over them '
           f'where more than one), M = {e.num_samples}; minADE / minFDE over {len(src)} held-out '
           f'windows, the distribution columns on the first window of {len(reds["kept"].index)} '
           f'scenes against {e.true_draws} true draws of each kind (jaxplan.data.redraws.ROUTES: '
           'kept junction choices, redrawn ones, and redrawn ones with every driver\'s hidden '
           'parameters drawn again).\n\n')
  text += table(('DDIM steps', 'eta', 'temperature', 'guidance', 'minADE m', 'minFDE m')
                + tuple(f'{k} ({routes})' for routes in reds for k in KEYS), rows)
  write(args.out, text)
  return per_run


if __name__ == '__main__':
  main()
