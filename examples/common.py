"""What the examples share: a small config and a few pre-training steps (not a training run:
`python train.py` is that; these scripts only need a model that has seen some data)."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
from tqdm import tqdm  # noqa: E402

from configs import synthetic  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.train import state as state_lib  # noqa: E402
from jaxplan.train.step import make_train_step  # noqa: E402


def small_config(cache_dir: str, encoder: str = 'graph'):
  """configs/synthetic.py:smoke with its synthetic pools cached in `cache_dir`."""
  c = synthetic.get_config('smoke')
  c.input.cache_dir = cache_dir
  c.predictor.encoder = encoder
  return c


def pretrain(config, steps: int, progress: bool = True):
  """(model, params, train source, [loss per step]) after `steps` DDPM pre-training steps."""
  src = pipeline.make_source(config, 'train', progress=False)
  with config.unlocked():
    config.train.num_steps = config.train.pretrain_steps = steps
  model, state, tx, _, _ = state_lib.build(config, src)
  step = jax.jit(make_train_step(model, tx, 'pretrain'))
  it = pipeline.train_iterator(src, config)
  losses = []
  for _ in tqdm(range(steps), desc=f'pre-train ({config.predictor.encoder})',
                disable=not progress):
    state, m = step(state, pipeline.to_batch(next(it)))
    losses.append(float(m['loss']))
  return model, state.params, src, losses
