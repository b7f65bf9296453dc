import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp
import pytest

from jaxplan.data import pipeline
from jaxplan.model import PlanningModel
from jaxplan.train import state as state_lib
from tests.train import tiny_config


@pytest.fixture(scope='session')
def tiny_cache(tmp_path_factory):
  return str(tmp_path_factory.mktemp('cache'))


@pytest.fixture(scope='session')
def tiny(tiny_cache):
  """Tiny config, its synthetic sources, a model, params and optimiser (shared by the tests)."""
  cfg = tiny_config.get_config()
  cfg.input.cache_dir = tiny_cache
  train_src = pipeline.make_source(cfg, 'train', progress=False)
  val_src = pipeline.make_source(cfg, 'val', progress=False)
  batch = jax.tree.map(jnp.asarray, pipeline.to_batch(
      pipeline.stack([train_src[i] for i in range(cfg.batch_size)])))
  model, params = PlanningModel.create(cfg, batch, jax.random.key(0))
  tx = state_lib.make_optimizer(cfg.train, cfg.train.num_steps)
  return dict(cfg=cfg, train_src=train_src, val_src=val_src, batch=batch, model=model,
              params=params, tx=tx)
