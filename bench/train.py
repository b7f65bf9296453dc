"""Training speed: steps/s and examples/s of the pre-training and joint steps, for the default
config and the paper-size predictor at a small batch, and seconds per epoch with the directed
lane graph vs the vectorized map encoder (the paper's Table II claim: about 3.3x faster).

Run: python bench/train.py [--quick]   -> bench/results/train.md
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench.common import header, table, time_jitted, write  # noqa: E402
from configs import default as default_config, womd  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.model import PlanningModel  # noqa: E402
from jaxplan.nn.predictor import count_params  # noqa: E402
from jaxplan.train import state as state_lib  # noqa: E402
from jaxplan.train.step import make_train_step  # noqa: E402


def measure(cfg, src, stage, batch_size, repeats):
  cfg.batch_size = batch_size
  arrays = pipeline.stack([src[i % len(src)] for i in range(batch_size)])
  batch = jax.tree.map(jnp.asarray, pipeline.to_batch(arrays))
  model, params = PlanningModel.create(cfg, batch, jax.random.key(0))
  tx = state_lib.make_optimizer(cfg.train, 1000)
  st = state_lib.create(params, tx, 0)
  step = make_train_step(model, tx, stage, dict(cfg.train.loss_weights), cfg.train.cost_scale)
  comp, med, _ = time_jitted(step, st, batch, repeats=repeats, min_time=2.0)
  return comp, med, count_params(params)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--quick', action='store_true')
  ap.add_argument('--out', default='bench/results/train.md')
  args = ap.parse_args()
  base = default_config.get_config()
  src = pipeline.make_source(base, 'train')
  reps = 3 if args.quick else 10

  rows = []
  cases = [('default (64 wide)', lambda c: None, 16), ('paper size (256 wide)', womd.paper_predictor, 4)]
  for name, tweak, b in cases:
    for stage in ('pretrain', 'joint'):
      cfg = default_config.get_config()
      tweak(cfg)
      comp, med, n = measure(cfg, src, stage, b, reps)
      rows.append((name, f'{n / 1e6:.2f}M', stage, b, f'{med * 1e3:.0f}', f'{1 / med:.2f}',
                   f'{b / med:.1f}', f'{comp:.0f}'))
      print(rows[-1], flush=True)
  text = header('Training step speed')
  text += ('Median over repeated calls of the jitted train step (forward, backward, optax '
           'update), after compilation. Joint = one single-step sample, control MLP, planner '
           '(2 GN iterations, step 0.4, M = 1) and all three losses + DDPM.\n\n')
  text += table(('model', 'params', 'stage', 'batch', 'ms/step', 'steps/s', 'examples/s',
                 'compile s'), rows)

  rows = []
  per_epoch = len(src) / base.batch_size
  times = {}
  for enc in ('graph', 'vector'):
    for stage in ('pretrain', 'joint'):
      cfg = default_config.get_config()
      cfg.predictor.encoder = enc
      _, med, n = measure(cfg, src, stage, base.batch_size, reps)
      times[enc, stage] = med * per_epoch
      rows.append((enc, f'{n / 1e6:.2f}M', stage, f'{med * 1e3:.0f}',
                   f'{med * per_epoch:.1f}'))
      print(rows[-1], flush=True)
  text += (f'\n## Directed lane graph vs vectorized map (Table II)\n\nSeconds per epoch of '
           f'{len(src)} samples at batch {base.batch_size} (default config, the same data).\n\n')
  text += table(('encoder', 'params', 'stage', 'ms/step', 's/epoch'), rows)
  for stage in ('pretrain', 'joint'):
    text += (f'\n- {stage}: vector / graph = '
             f'{times["vector", stage] / times["graph", stage]:.2f}x')
  text += ('\n\nThe paper reports 580 s vs 176 s per epoch (3.3x) on WOMD on a GPU. Here the '
           'graph encoder works on L = 64 lane-segment nodes per scene, shared by all agents, '
           'while the vectorized map encodes A x 6 local lanes of 100 points per agent.\n')
  write(args.out, text)


if __name__ == '__main__':
  main()
