"""Test fixtures: re-exports the planner's example problems, plus default weights, and the
environment of the suite's subprocesses."""
import os

from jaxplan.planner.examples import batch, crossing_problem, curved_route, random_problem, straight_route  # noqa: F401


WEIGHTS = dict(speed=1.0, acc=1.0, jerk=1.0, steer=1.0, steer_rate=1.0, lane_xy=2.0,
               lane_heading=10.0, red_light=10.0, safety=10.0)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def subprocess_env(xla_flags: str = '', precise: bool = False, **kw) -> dict:
  """The environment for a train.py / evaluate.py / bench subprocess: the repo on PYTHONPATH,
  the suite's XLA flags (tests/conftest.py; precise: without the loop-emitter flag, for checks
  at float64 rounding) plus `xla_flags`, any other variables from kw."""
  from tests.conftest import PRECISE_XLA_FLAGS, SUITE_XLA_FLAGS
  base = PRECISE_XLA_FLAGS if precise else SUITE_XLA_FLAGS
  return dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS=f'{base} {xla_flags}'.strip(), **kw)


def jit_for_runtime(fn, static_argnames=()):
  """jax.jit for the few tests whose time is running, not compiling (large batches, many
  iterations): compiled at XLA's full backend optimisation (level 3), not the suite's level 0
  (tests/conftest.py) and with XLA's fusion emitters (which the suite turns off), ~2.5x faster
  to run and ~1.3x slower to compile. One executable per
  (static arguments, shapes, dtypes); static arguments are passed by keyword."""
  import jax
  import numpy as np
  jitted = jax.jit(fn, static_argnames=static_argnames)
  compiled = {}

  def call(*args, **kwargs):
    static = tuple(sorted((k, kwargs.pop(k)) for k in static_argnames if k in kwargs))
    leaves, tree = jax.tree.flatten((args, kwargs))
    key = (static, tree, tuple((np.shape(x), x.dtype if hasattr(x, 'dtype') else np.result_type(x))
                               for x in leaves))
    if key not in compiled:
      compiled[key] = jitted.lower(*args, **kwargs, **dict(static)).compile(
          compiler_options={'xla_backend_optimization_level': 3,
                            'xla_cpu_use_fusion_emitters': True})
    return compiled[key](*args, **kwargs)
  return call


def rounding_spread(fn, args, rel: float = 1e-6, trials: int = 6):
  """How far `fn` amplifies rounding: the largest change of fn(*args) (an array) when each
  floating array of args is multiplied by (1 + rel * N(0, 1)) noise (rel 1e-6: ~8 float32 ulps).

  For comparisons of two programs that compute the same thing (a row staged vs jitted whole):
  they differ by rounding, which a few Gauss-Newton steps on an ill-conditioned or kinked cost
  amplify by a factor no fixed tolerance knows (the tiny untrained models' plans: 1e-7 relative
  in the inputs moves them by up to 6 cm, by 6 um on a well-conditioned one). fn is jitted once.
  """
  import jax
  import jax.numpy as jnp
  f = jax.jit(fn)
  ref = f(*args)
  worst = 0.0
  for i in range(trials):
    keys = iter(jax.random.split(jax.random.key(i), len(args)))
    noisy = [a * (1 + rel * jax.random.normal(next(keys), jnp.shape(a), jnp.asarray(a).dtype))
             if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a for a in args]
    worst = max(worst, float(jnp.max(jnp.abs(f(*noisy) - ref))))
  return worst
