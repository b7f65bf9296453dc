import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.planner import PlannerConfig, make_context
from jaxplan.planner.costs import safety_residual
from jaxplan.planner.cvar import top_k_mean, top_k_residuals
from jaxplan.planner.dynamics import rollout
from tests.helpers import crossing_problem
from tests.planner import numpy_ref


@pytest.mark.parametrize('m', [1, 5, 10, 20])
@pytest.mark.parametrize('delta', [0.1, 0.3])
def test_top_k_mean_and_residuals_match_numpy_sort(m, delta):
  rng = np.random.default_rng(m)
  gaps = rng.exponential(size=(10, m)).astype(np.float32) * (rng.random((10, m)) < 0.6)
  k = max(1, math.ceil(m * delta - 1e-9))
  ref_mean = np.sort(gaps, -1)[:, ::-1][:, :k].mean(-1)
  np.testing.assert_allclose(top_k_mean(jnp.asarray(gaps), k), ref_mean, rtol=1e-6)
  res = top_k_residuals(jnp.asarray(gaps), delta, jnp.ones(m, bool))
  assert res.shape == (10,)                     # one row per key time: the top-k mean
  np.testing.assert_allclose(res, ref_mean, rtol=1e-6)
  np.testing.assert_allclose(float(res.sum()), numpy_ref.cvar(gaps, delta, np.ones(m, bool)),
                             rtol=1e-5)
  # Padded samples (appended with huge gaps, marked invalid) never change the result.
  padded = np.c_[gaps, np.full((10, 3), 1e3, np.float32)]
  valid = np.r_[np.ones(m, bool), np.zeros(3, bool)]
  np.testing.assert_allclose(top_k_mean(jnp.asarray(padded), k, jnp.asarray(valid)[None]),
                             ref_mean, rtol=1e-6)
  res_p = top_k_residuals(jnp.asarray(padded), delta, jnp.asarray(valid))
  np.testing.assert_allclose(float(res_p.sum()), float(res.sum()), rtol=1e-6)


def _safety(problem, cfg=PlannerConfig(), sample_valid=None):
  ctx = make_context(problem['ev_state'], problem['ev_size'], problem['route'],
                     problem['speed_limit'], problem['agents'], problem['agents_size'],
                     problem['agents_valid'], cfg, sample_valid=sample_valid)
  states = rollout(ctx.ev_state, jnp.asarray(problem['u0']))
  return np.asarray(safety_residual(None, states, ctx, cfg))


def test_safety_sees_the_worst_sample_and_ignores_masked_agents():
  p = crossing_problem(num_crossing=1)
  base = _safety(p)
  assert base.sum() > 0          # k = 1: the single crossing sample sets the residual
  none = crossing_problem(num_crossing=0)
  assert _safety(none).sum() == 0
  # A masked agent sitting right in front of the EV (with NaN elsewhere) changes nothing.
  q = crossing_problem(num_crossing=1)
  q['agents'][:, 1, :, :] = [8.0, 0.0, 0.0]
  q['agents'][:3, 1, :5, 0] = np.nan
  q['agents_size'][1] = (4.0, 2.0)
  np.testing.assert_array_equal(_safety(q), base)
  # Marking the crossing sample as padding removes its gap.
  valid = np.ones(10, bool)
  valid[0] = False
  assert _safety(p, sample_valid=valid).sum() == 0


@pytest.mark.parametrize('m,delta', [(1, 0.1), (5, 0.3), (10, 0.1), (10, 1.0), (20, 0.1),
                                     (20, 0.5)])
def test_identical_samples_give_the_same_safety_cost_for_any_m_and_delta(m, delta):
  """CVaR of M copies of one future is that future's gap: the safety cost must not depend on M
  or delta (rows of gap / k made it k-fold weaker: 10x at delta = 1, 2x at M = 20)."""
  p = crossing_problem(num_samples=1, num_crossing=1)
  ref = _safety(p, PlannerConfig(cvar_delta=0.1))
  assert (ref ** 2).sum() > 0
  q = dict(p, agents=np.repeat(p['agents'], m, axis=0))
  got = _safety(q, PlannerConfig(cvar_delta=delta))
  np.testing.assert_allclose((got ** 2).sum(), (ref ** 2).sum(), rtol=1e-5)
