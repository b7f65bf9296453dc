import importlib.metadata
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# One XLA compilation cache for the whole suite: both xdist workers and every train.py /
# evaluate.py / bench subprocess compile the same programs (train steps, planners, evaluation),
# which is most of the suite's time on 2 cores. A cached program is reused only for identical
# HLO, compile options, devices and jax version, so no result can change; set before jax is
# imported, and inherited by the subprocesses through the environment.
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(ROOT, '.jax_cache'))
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0.5')
# Compiling, not running, is most of the suite's time (tiny shapes, a few calls per program):
# LLVM's optimisation level 0 halves XLA:CPU's compile time (the tiny joint step: 46 -> 26 s)
# and runs ~2-4x slower. It changes code generation only, not the HLO, so results agree with
# the default level to rounding, which every tolerance here already allows (CI and users run on
# other CPUs). XLA:CPU's older loop emitters instead of its MLIR fusion emitters
# (xla_cpu_use_fusion_emitters=false) halve the compile time again (the tiny joint step's
# gradient: 29 -> 16 s on a 2-core Xeon; the suite 25 -> 17 min) and run ~1.4x slower; same
# HLO, and the float32 tests agree within their tolerances. Not in float64 to rounding: the
# 4-device float64 train step of tests/train/multidevice_check.py (the Frenet gap model) then
# differs from the single-device one by 5e-5 to 3e-4 in the planner cost (3e-8 with the fusion
# emitters), as it does with the YNN fusions off (jaxplan/xla_env.py): a discrete choice of the
# Frenet term flips (the circles model agrees to 1e-7 under either flag set), so that check runs
# with PRECISE_XLA_FLAGS. Subprocesses inherit the flags (tests.helpers.subprocess_env); the few
# runtime-bound tests compile with neither (tests.helpers.jit_for_runtime).
from jaxplan import xla_env  # noqa: E402  (imports no jax)
PRECISE_XLA_FLAGS = '--xla_backend_optimization_level=0'
SUITE_XLA_FLAGS = PRECISE_XLA_FLAGS
# XLA aborts the process on a flag it does not know: only for the jaxlib known to have it
if importlib.metadata.version('jaxlib').startswith(xla_env.KNOWN_JAXLIB):
  SUITE_XLA_FLAGS += ' --xla_cpu_use_fusion_emitters=false'
os.environ['XLA_FLAGS'] = SUITE_XLA_FLAGS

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
