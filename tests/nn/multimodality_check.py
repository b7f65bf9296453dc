"""Trains the predictor briefly on junction scenes and prints one JSON line with the minFDE and
meanFDE over M = 10 samples (run by tests/nn/test_predictor.py; `PYTHONPATH=. python
tests/nn/multimodality_check.py` prints them). The training step alone is compiled at XLA's
full optimisation level: its 400 steps are runtime-bound, unlike the rest, whose compiles
dominate."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxplan.batch import collate
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.synthetic import generate_scene
from jaxplan.nn.predictor import PredictorConfig, init
from tests.helpers import jit_for_runtime

CFG = PredictorConfig(dim=32, heads=2, gat_layers=2, denoiser_layers=1, num_samples=10,
                      ddim_steps=10, memory_stride=4, steps_per_token=2)


def main(num_scenes=40, steps=400):
  scenes = [generate_scene(s, layout='junction4' if s % 2 else 'tjunction')
            for s in range(num_scenes)]
  data = collate([x for sc in scenes for x in make_samples(sc, FeatureConfig())])
  net, params = init(jax.random.PRNGKey(0), jax.tree_util.tree_map(lambda x: x[:16], data), CFG)
  tx = optax.adam(2e-3)
  opt = tx.init(params)

  def step(params, opt, data, idx, key):      # data an argument: a closed-over array is a constant
    b = jax.tree_util.tree_map(lambda x: x[idx], data)
    loss, g = jax.value_and_grad(lambda p: net.loss(p, b, key)[0])(params)
    upd, opt = tx.update(g, opt, params)
    return optax.apply_updates(params, upd), opt, loss
  step = jit_for_runtime(step)

  rng = np.random.default_rng(0)
  for i in range(steps):
    idx = jnp.asarray(rng.choice(data.batch_size, 16, replace=False))
    params, opt, _ = step(params, opt, data, idx, jax.random.PRNGKey(i))
  test = jax.tree_util.tree_map(lambda x: x[:32], data)
  enc = jax.jit(net.encode)(params, test)
  acts = jax.jit(lambda p, e, k: net.sample(p, e, k))(params, enc, jax.random.PRNGKey(7))
  states = net.states(enc, acts)                                       # [B, M, A, T, 5]
  fde = jnp.linalg.norm(states[:, :, :, -1, :2] - test.future[:, None, :, -1, :2], axis=-1)
  valid = test.future_valid[:, :, -1] & test.agents_valid[:, :, -1]   # [B, A]
  min_fde = float(jnp.sum(jnp.min(fde, 1) * valid) / jnp.sum(valid))
  mean_fde = float(jnp.sum(jnp.mean(fde, 1) * valid) / jnp.sum(valid))
  return {'min_fde': min_fde, 'mean_fde': mean_fde}


if __name__ == '__main__':
  print(json.dumps(main()))
