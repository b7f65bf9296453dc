"""Predictor speed: encode, one denoiser call and full DDIM sampling (20 steps, M = 10).

Run: python bench/predictor.py [--quick]   -> bench/results/predictor.md
"""
import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench.common import header, table, time_jitted, write  # noqa: E402
from configs import default as default_config  # noqa: E402
from jaxplan.batch import collate  # noqa: E402
from jaxplan.data.features import FeatureConfig, make_samples  # noqa: E402
from jaxplan.data.synthetic import generate_scene  # noqa: E402
from jaxplan.nn.predictor import PredictorConfig, count_params, init  # noqa: E402


def batch_of(samples, b):
  return collate([samples[i % len(samples)] for i in range(b)])


def peak_bytes(fn, *args):
  try:
    m = jax.jit(fn).lower(*args).compile().memory_analysis()
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
  except Exception:  # noqa: BLE001  (not every backend reports it)
    return -1


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--quick', action='store_true')
  ap.add_argument('--out', default='bench/results/predictor.md')
  args = ap.parse_args()
  base = PredictorConfig.from_config(default_config.get_config().predictor)
  configs = {'default': base,
             'paper (256 wide)': dataclasses.replace(base, dim=256, heads=8, gat_layers=3,
                                                     denoiser_layers=4, ff_mult=4,
                                                     memory_stride=1, steps_per_token=1)}
  samples = [s for seed in range(4) for s in make_samples(generate_scene(seed), FeatureConfig())]
  rows, mem_rows = [], []
  for name, cfg in configs.items():
    for enc in ('graph', 'vector'):
      c = dataclasses.replace(cfg, encoder=enc)
      net, params = init(jax.random.PRNGKey(0), batch_of(samples, 1), c)
      for b in ((1,) if args.quick else (1, 32)):
        batch = batch_of(samples, b)
        key = jax.random.PRNGKey(1)
        encode = lambda p, bt: net.encode(p, bt)
        enc_out = jax.jit(encode)(params, batch)
        x = jax.random.normal(key, batch.future.shape)
        k = jnp.full((b,), 50)
        denoise = lambda p, e, x, k: net.denoise(p, e, x, k)
        sample = lambda p, bt, key: net.sample(p, net.encode(p, bt), key, num_samples=10,
                                               num_steps=20)
        c_e, t_e, _ = time_jitted(encode, params, batch)
        c_d, t_d, _ = time_jitted(denoise, params, enc_out, x, k)
        c_s, t_s, _ = time_jitted(sample, params, batch, key, repeats=5)
        rows.append((name, enc, b, f'{t_e * 1e3:.2f}', f'{t_d * 1e3:.2f}', f'{t_s * 1e3:.1f}',
                     f'{t_s * 1e3 / b:.1f}', f'{c_e + c_d + c_s:.1f}'))
        print(rows[-1], flush=True)
        if b == 1 or enc == 'graph':
          mem_rows.append((name, enc, b, f'{count_params(params):,}',
                           f'{peak_bytes(sample, params, batch, key) / 2 ** 20:.1f}'))
  text = header('Predictor benchmark (CPU, jitted)')
  text += ('Synthetic batches (A = 11 agents, H = 20, T = 50, L = 64 lane nodes). "sample" = encode '
           '+ 20 DDIM steps for M = 10 joint futures in one call (the M samples vmapped, the '
           'steps a lax.scan). Median after compilation; compile time is the sum over the three '
           'functions.\n\n')
  text += table(('config', 'encoder', 'B', 'encode ms', 'one denoiser call ms',
                 'sample (20 DDIM, M=10) ms', 'sample ms / scene', 'compile s'), rows)
  text += '\n## Parameters and memory\n\n'
  text += ('Peak memory = XLA\'s buffer assignment for the sampling function (arguments + '
           'outputs + temporaries), from `compiled.memory_analysis()`.\n\n')
  text += table(('config', 'encoder', 'B', 'parameters', 'sampling memory MiB'), mem_rows)
  write(args.out, text)


if __name__ == '__main__':
  main()
