"""Replace the DDIM sampler in a trained model's evaluation.

    python examples/swap_sampler.py                          # pre-trains a tiny model here first
    python examples/swap_sampler.py --workdir runs/default --config configs/default.py

A sampler is a pure function sampler(denoise_fn, schedule, shape, key) -> x0 (normalised
actions); `dataclasses.replace(model.net, sampler=fn)` swaps it, and the whole evaluation (the
M samples, the planner against them, every metric) runs with it. Here: DDPM's ancestral sampler
(every one of the training steps, fresh noise at each) against the default DDIM (20 steps,
deterministic); the table shows what changes in accuracy, spread and planning.
"""
import argparse
import dataclasses
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from examples.common import pretrain, small_config  # noqa: E402
from jaxplan.cli import load_config  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.eval import open_loop  # noqa: E402

SHOWN = ('min_ade', 'min_fde', 'diversity', 'collision', 'plan_l2_mean')


def ancestral_sampler(denoise_fn, schedule, shape, key):
  """DDPM ancestral sampling in the x0 parameterisation: x_{k-1} ~ q(x_{k-1} | x_k, x0_hat) for
  k = K-1 .. 0, as a lax.scan. [shape]"""
  ab = schedule.alpha_bar
  ab_prev = jnp.concatenate([jnp.ones(1), ab[:-1]])
  beta = 1.0 - ab / ab_prev
  k0, key = jax.random.split(key)
  x = jax.random.normal(k0, shape)

  def body(x, inp):
    k, kk = inp
    x0 = jnp.clip(denoise_fn(x, jnp.full((shape[0],), k, jnp.int32)), -5.0, 5.0)
    # posterior mean and variance of q(x_{k-1} | x_k, x0)
    c0 = jnp.sqrt(ab_prev[k]) * beta[k] / (1.0 - ab[k])
    ck = jnp.sqrt(1.0 - beta[k]) * (1.0 - ab_prev[k]) / (1.0 - ab[k])
    var = beta[k] * (1.0 - ab_prev[k]) / (1.0 - ab[k])
    noise = jnp.where(k > 0, jnp.sqrt(var), 0.0) * jax.random.normal(kk, shape)
    return c0 * x0 + ck * x + noise, None

  steps = jnp.arange(schedule.num_steps - 1, -1, -1)
  x, _ = jax.lax.scan(body, x, (steps, jax.random.split(key, schedule.num_steps)))
  return x


def evaluate(model, params, source, config, key):
  fn = open_loop.make_evaluate_fn(model, config.eval.num_samples, config.eval.ddim_steps)
  t0 = time.time()
  out = open_loop.aggregate(open_loop.run_split(fn, params, source, config.eval.batch_size, key))
  return out, time.time() - t0


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--workdir', help='a trained run (train.py --workdir); default: pre-train here')
  ap.add_argument('--config', default='configs/synthetic.py:smoke')
  ap.add_argument('--steps', type=int, default=30, help='pre-training steps without --workdir')
  ap.add_argument('--cache_dir', default=os.path.join(tempfile.gettempdir(), 'jaxplan-examples'))
  args = ap.parse_args(argv)
  if args.workdir:
    from jaxplan.train.checkpoint import load_trained
    config = load_config(args.config)
    model, params, _ = load_trained(config, args.workdir, pipeline.make_source(config, 'train'))
  else:
    config = small_config(args.cache_dir)
    model, params, _, _ = pretrain(config, args.steps)
  val = pipeline.make_source(config, 'val', progress=False)
  key = jax.random.key(0)
  rows = {}
  rows['DDIM (the default)'] = evaluate(model, params, val, config, key)
  swapped = dataclasses.replace(model, net=dataclasses.replace(model.net,
                                                              sampler=ancestral_sampler))
  rows['DDPM ancestral'] = evaluate(swapped, params, val, config, key)
  print(f'\n{"sampler":20s} ' + ' '.join(f'{k:>10s}' for k in SHOWN) + '   seconds')
  for name, (m, sec) in rows.items():
    print(f'{name:20s} ' + ' '.join(f'{m[k]:10.3f}' for k in SHOWN) + f'   {sec:7.1f}')
  return rows


if __name__ == '__main__':
  main()
