"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=4: compares a data-parallel train
step (batch sharded over 4 devices, state replicated) with the single-device step on the same
global batch. Prints one JSON line: max differences per stage.

In float64: sharding only reorders float operations (the gradient all-reduce, per-device
reductions), which costs ~1e-16 relative per operation, and the two programs then agree to far
below 1e-8. In float32 the planner's discrete choices (the closest agent, the CVaR top-k) can
flip on a 1-ulp difference at an untrained initialisation, which no tolerance derived from the
algorithm can bound.
"""
import json
import sys

import jax

jax.config.update('jax_enable_x64', True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxplan.data import pipeline  # noqa: E402
from jaxplan.model import PlanningModel  # noqa: E402
from jaxplan.train import sharding, state as state_lib  # noqa: E402
from jaxplan.train.step import make_train_step  # noqa: E402
from tests.train import tiny_config  # noqa: E402


def _f64(tree):
  return jax.tree.map(lambda x: x.astype(np.float64) if np.issubdtype(x.dtype, np.floating)
                      else x, tree)


def main(cache_dir):
  assert jax.device_count() == 4, jax.devices()
  cfg = tiny_config.get_config()
  cfg.input.cache_dir = cache_dir
  cfg.batch_size = 4
  # The paper's gap model. Measured at 7324a9f on a 2-core Xeon (AVX-512), absolute cost
  # difference / parameter difference as a fraction of the update: 'frenet' 1.6e-8 / 6.7e-7
  # under PRECISE_XLA_FLAGS but 2.7e-4 / 3.2e-4 under the suite's loop emitters
  # (tests/conftest.py), so a discrete choice of the Frenet term (the corridor band or the route
  # projection) flips between two float64 evaluations that only order operations differently;
  # 'circles' (the configs' default) 1.2e-7 / 8.5e-7 under both flag sets (at 77311e2 on an AMD
  # EPYC: 9e-6 / 1.1e-4). It stays 'frenet' under PRECISE_XLA_FLAGS, the combination measured on
  # both CPUs; the sharding itself is the same for either model: the planner runs per scene
  # under the batch's sharding.
  cfg.planner.safety = 'frenet'
  src = pipeline.make_source(cfg, 'train', progress=False)
  arrays = _f64(pipeline.stack([src[i % len(src)] for i in range(4)]))
  batch1 = jax.tree.map(jnp.asarray, pipeline.to_batch(arrays))
  model, params = PlanningModel.create(cfg, batch1, jax.random.key(0))
  params = _f64(params)
  # Plain SGD: Adam's first step is lr * sign(g), which turns rounding in near-zero gradients
  # into full-size differences; SGD shows the gradient all-reduce itself.
  import optax
  tx = optax.sgd(1e-2)
  state = state_lib.create(params, tx, 0)
  mesh = sharding.make_mesh()
  out = {}
  # the joint step contains the pre-training (DDPM) loss (train.loss_weights.denoise > 0), so it
  # covers both stages' sharding
  assert cfg.train.loss_weights.denoise > 0
  for stage in ('joint',):
    step = jax.jit(make_train_step(model, tx, stage, dict(cfg.train.loss_weights),
                                   cfg.train.cost_scale))
    s1, m1 = step(jax.device_put(state, jax.devices()[0]), batch1)
    sb = sharding.shard_batch(arrays, mesh)
    s4, m4 = step(sharding.replicate(state, mesh), sb)
    shards = len(sb.agents.sharding.device_set)
    dp = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
             for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s4.params)))
    moved = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(state.params)))
    out[stage] = {'terms': {k: (float(m1[k]), float(m4[k])) for k in m1},
                  'loss_1': float(m1['loss']), 'loss_4': float(m4['loss']),
                  'max_param_diff': dp, 'max_param_update': moved, 'batch_shards': shards,
                  'dtype': str(m4['loss'].dtype)}
  print(json.dumps(out))


if __name__ == '__main__':
  main(sys.argv[1])
