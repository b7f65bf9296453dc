import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxplan.planner import PlannerConfig, plan
from tests.helpers import WEIGHTS, batch, crossing_problem, jit_for_runtime, random_problem

TERMS = ('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy', 'lane_heading', 'safety')
CFG = PlannerConfig(terms=TERMS)
NO_SAFETY = PlannerConfig(terms=TERMS[:-1])
W = {k: WEIGHTS[k] for k in TERMS}


@functools.partial(jax.jit, static_argnames=('cfg', 'iterations', 'step_size'))
def _plan(p, weights, cfg=CFG, iterations=50, step_size=0.2):
  return plan(p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'],
              p['route'], p['speed_limit'], weights, cfg=cfg, ev_size=p['ev_size'],
              iterations=iterations, step_size=step_size, tol=1e-2)


def _x_at(result, step):
  return float(result.states[0, step - 1, 0])


def test_cvar_yields_to_a_minority_crossing_sample_but_single_prediction_does_not():
  p = batch(crossing_problem(num_samples=10, num_crossing=3), 1)
  cvar = _plan(p, W)
  off = _plan(p, {k: W[k] for k in TERMS[:-1]}, cfg=NO_SAFETY)
  # A single prediction that misses the crossing (one of the 7 waiting samples):
  single = dict(p, agents=p['agents'][:, 5:6])
  one = _plan(single, W)
  x_cvar, x_off, x_one = _x_at(cvar, 30), _x_at(off, 30), _x_at(one, 30)
  assert x_off > 28.0                     # without the safety term it keeps ~10 m/s
  assert x_cvar < x_off - 3.0             # CVaR (k = 1) slows down for the 3/10 crossing mode
  assert float(cvar.states[0, :30, 3].min()) < 8.5
  assert abs(x_one - x_off) < 0.5         # a single non-crossing prediction sees no risk


def test_batched_plan_equals_per_scene_plans():
  """vmap over the batch changes only the order of float operations (other vector widths on
  other CPUs), never the plan. In float64 a reordering costs ~1e-16 relative per operation; 50
  damped Gauss-Newton steps on systems with condition numbers up to ~1e6 amplify that to well
  below 1e-9 of the controls' scale (6e-8 absolute was seen on an AMD EPYC), so 1e-6 relative
  to the controls' scale is a bound with wide margin that a real batching bug (a scene reading
  another's agents, a wrong mask) still breaks by orders of magnitude."""
  rng = np.random.default_rng(0)
  with jax.enable_x64(True):   # float64, so 50 iterations of rounding do not blur the check
    probs = [random_problem(rng, dtype=np.float64) for _ in range(3)]
    stacked = {k: np.stack([q[k] for q in probs]) for k in probs[0]}
    res = _plan(stacked, W)
    for i, q in enumerate(probs):
      single = _plan(batch(q, 1), W)
      scale = float(np.abs(single.controls[0]).max())
      assert scale > 0.1
      np.testing.assert_allclose(res.controls[i], single.controls[0], rtol=1e-6,
                                 atol=1e-6 * scale)
    # the check can fail: another scene's plan is far outside that bound
    assert np.abs(np.asarray(res.controls[0]) - np.asarray(res.controls[1])).max() > 1e-2


def test_cost_non_increasing_on_smooth_lane_keeping():
  rng = np.random.default_rng(1)
  p = batch(random_problem(rng), 1)
  cfg = PlannerConfig(terms=('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy',
                             'lane_heading'))
  res = _plan(p, {k: W[k] for k in cfg.terms}, cfg=cfg, iterations=30, step_size=0.5)
  costs = np.r_[np.asarray(res.cost_history[0]), float(res.cost[0])]
  assert costs[-1] < 0.2 * costs[0]
  assert np.all(np.diff(costs) <= 1e-3 * costs[0])


def test_track_best_returns_the_lowest_cost_iterate_of_a_cycling_solve():
  """DIPP's test setting keeps the best solution seen: with full steps the circles term makes
  this problem's cost cycle (the last iterate is 6x the best), and track_best returns the
  iterate of the lowest cost, whose re-evaluated cost is that minimum."""
  p = batch(random_problem(np.random.default_rng(2)), 1)
  cfg = PlannerConfig(terms=TERMS, safety='circles')
  run = jax.jit(lambda p, tb: plan(
      p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'], p['route'],
      p['speed_limit'], W, cfg=cfg, ev_size=p['ev_size'], iterations=12, step_size=1.0,
      track_best=tb), static_argnums=1)
  last, best = run(p, False), run(p, True)
  history = np.asarray(last.cost_history[0])
  assert float(last.cost[0]) > 2.0 * history.min()               # it really cycles
  # against its own iterates (the same program: no cross-program rounding in a cycling solve)
  own = np.asarray(best.cost_history[0])
  np.testing.assert_allclose(float(best.cost[0]), own.min(), rtol=1e-6)
  again = run(dict(p, u0=np.asarray(best.controls)), False).cost_history[0, 0]
  np.testing.assert_allclose(float(again), own.min(), rtol=1e-4)   # a float32 sum re-evaluated


def test_gradients_match_central_finite_differences():
  rng = np.random.default_rng(2)
  with jax.enable_x64(True):
    p = {k: (v.astype(np.float64) if np.asarray(v).dtype == np.float32 else v)
         for k, v in batch(crossing_problem(num_crossing=3), 1).items()}
    p['agents'] = np.nan_to_num(p['agents'])
    p['u0'] = rng.normal(size=p['u0'].shape) * 0.3
    w0 = {k: jnp.asarray(v, jnp.float64) for k, v in W.items()}
    target = jnp.asarray(np.linspace(0, 35, 50))

    def loss(u0, agents, weights):
      q = dict(p, u0=u0, agents=agents)
      r = plan(q['ev_state'], q['u0'], q['agents'], q['agents_size'], q['agents_valid'],
               q['route'], q['speed_limit'], weights, cfg=CFG, ev_size=q['ev_size'],
               iterations=2, step_size=0.4)
      return jnp.sum((r.states[0, :, 0] - target) ** 2) + jnp.sum(r.states[0, :, 1] ** 2)

    args = (jnp.asarray(p['u0']), jnp.asarray(p['agents']), w0)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
    f = jax.jit(loss)
    eps = 1e-6
    for i, g in enumerate(grads[:2]):
      v = rng.normal(size=args[i].shape)
      if i == 1:
        v = v * (np.arange(4) == 0)[None, None, :, None, None]  # valid agent only
      plus = list(args); minus = list(args)
      plus[i] = args[i] + eps * v; minus[i] = args[i] - eps * v
      fd = (f(*plus) - f(*minus)) / (2 * eps)
      np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-5, atol=1e-6)
      assert float(jnp.abs(g).max()) > 0
    for k in ('speed', 'lane_xy', 'safety', 'jerk'):
      wp = dict(w0); wm = dict(w0)
      wp[k] = w0[k] + eps; wm[k] = w0[k] - eps
      fd = (f(args[0], args[1], wp) - f(args[0], args[1], wm)) / (2 * eps)
      np.testing.assert_allclose(float(grads[2][k]), float(fd), rtol=1e-5, atol=1e-6)
    assert abs(float(grads[2]['safety'])) > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000),
       mode=st.sampled_from(['one_weight', 'huge', 'zero_speed', 'no_agents', 'nan_masked']),
       keep=st.sampled_from(TERMS))
def test_outputs_always_finite(seed, mode, keep):
  rng = np.random.default_rng(seed)
  p = batch(random_problem(rng), 1)
  w = dict(W)
  if mode == 'one_weight':
    w = {k: (v if k == keep else 0.0) for k, v in W.items()}
  elif mode == 'huge':
    w = {k: 1e6 for k in W}
  elif mode == 'zero_speed':
    p['ev_state'][:, 3] = 0.0
  elif mode == 'no_agents':
    p['agents_valid'][:] = False
  elif mode == 'nan_masked':
    p['agents_valid'][0, -1] = False
    p['agents'][0, :, -1] = np.nan
    p['agents_size'][0, -1] = np.nan
  res = _plan(p, {k: jnp.float32(v) for k, v in w.items()})
  for arr in (res.controls, res.states, res.cost):
    assert np.all(np.isfinite(np.asarray(arr))), mode


def test_plan_flags_every_scene_it_cannot_plan_for():
  """ok (and converged) is False for a scene whose valid agent has a NaN size or future, whose
  EV state or speed limit is NaN, or whose route has one distinct point; the other scenes of the
  batch are unaffected, and check_plan_inputs names the field outside jit."""
  from jaxplan.planner import check_plan_inputs
  p = batch(crossing_problem(num_samples=4, num_crossing=1), 6)
  p['agents_size'][1, 0, 0] = np.nan                  # valid agent 0: NaN length
  p['agents'][2, 1, 0, 7, 1] = np.nan                 # valid agent 0, sample 1: NaN future
  p['ev_state'][3, 3] = np.nan                        # NaN EV speed
  p['speed_limit'][4] = np.nan
  p['route'][5] = p['route'][5, :1]                   # every route point the same
  p['agents'][0, :, 2] = np.nan                       # an invalid agent: NaN is fine there
  res = _plan(p, W, iterations=3)
  np.testing.assert_array_equal(np.asarray(res.ok), [True, False, False, False, False, False])
  assert not np.asarray(res.converged[1:]).any()
  assert np.isfinite(np.asarray(res.states[0])).all()
  args = lambda q: (q['ev_state'], q['u0'], q['agents'], q['agents_size'], q['agents_valid'],
                    q['route'], q['speed_limit'], q['ev_size'])
  good = {k: v[:1] for k, v in p.items()}
  check_plan_inputs(*args(good))
  for i, msg in ((1, 'size of a valid agent'), (2, 'future of a valid agent'),
                 (3, 'ev_state'), (4, 'speed_limit'), (5, 'fewer than two distinct points')):
    with pytest.raises(ValueError, match=msg):
      check_plan_inputs(*args({k: v[i:i + 1] for k, v in p.items()}))
  with pytest.raises(ValueError, match='R >= 2'):
    check_plan_inputs(*args(dict(good, route=good['route'][:, :1])))
  with pytest.raises(ValueError, match='R >= 2'):
    _plan(dict(good, route=good['route'][:, :1]), W, iterations=1)


def _forward_problem(rng, kind):
  """A stopped or slow lead vehicle 8-25 m ahead in the EV lane (kind 0), an agent crossing the
  lane ahead in some samples (1), or a red light 5-40 m ahead (2); EV speed 0-12 m/s."""
  p = crossing_problem(num_samples=10, num_crossing=int(rng.integers(0, 11)),
                       seed=int(rng.integers(1 << 30)))
  t = 0.1 * np.arange(1, 51)
  stop_s = np.float32(np.inf)
  if kind == 0:
    gap, v_lead = rng.uniform(8, 25), rng.uniform(0, 3) * (rng.random() < 0.7)
    p['agents'][:, 0, :, 0] = gap + v_lead * t * rng.uniform(0.8, 1.2, (10, 1))
    p['agents'][:, 0, :, 1:] = 0.0
    p['agents_size'][0] = (4.5, 2.0)
  elif kind == 1:
    p['agents'][:, 0, :, 0] = rng.uniform(12, 40)
  else:
    p['agents_valid'][0] = False
    stop_s = np.float32(rng.uniform(5, 40))
  p['ev_state'][3] = rng.uniform(0, 12)
  p['speed_limit'] = np.float32(rng.uniform(5, 15))
  p['u0'] = (rng.normal(size=(50, 2)) * [2.0, 0.05]).astype(np.float32)
  p['stop_s'] = stop_s
  return p


@functools.partial(jit_for_runtime, static_argnames=('cfg',))
def _plan_stop(p, weights, cfg):
  """125 problems x 10 samples x 50 iterations: bound by running, not compiling."""
  return plan(p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'],
              p['route'], p['speed_limit'], weights, cfg=cfg, ev_size=p['ev_size'],
              iterations=50, step_size=0.2, stop_s=p['stop_s'])


STOP_BATCH = 125     # one compiled shape per gap model for the tests below


@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_plans_never_reverse(seed):
  """500 problems in all (250 per example, half per gap model; new seeds on every run): slow or
  stopped lead vehicles, crossing agents and red lights, from any speed; the old free-speed
  model planned down to -15 m/s here."""
  rng = np.random.default_rng(seed)
  for safety in ('frenet', 'circles'):
    ps = [_forward_problem(rng, i % 3) for i in range(STOP_BATCH)]
    p = {k: np.stack([q[k] for q in ps]) for k in ps[0]}
    cfg = PlannerConfig(terms=TERMS + ('red_light',), safety=safety)
    res = _plan_stop(p, dict(W, red_light=WEIGHTS['red_light']), cfg=cfg)
    v = np.asarray(res.states[..., 3])
    assert np.isfinite(v).all() and v.min() >= -0.05, (safety, v.min())


@pytest.mark.parametrize('safety', ['frenet', 'circles'])
def test_a_stopped_ev_behind_a_stopped_lead_vehicle_stays_stopped(safety):
  """Standstill is an ordinary solution: finite, ok, no creeping into the lead, no reversing.
  (With plain circles the hinge is inactive at the first linearisation, 7 m behind the lead, and
  the plan drove through it: the in-path following distance of `circle_gaps` fixed that.)"""
  p = batch(crossing_problem(num_samples=10, num_crossing=0), STOP_BATCH)
  p['ev_state'][:, 3] = 0.0
  p['agents'][:, :, 0, :, 0] = 7.0                                  # stopped 7 m ahead
  p['agents'][:, :, 0, :, 1:] = 0.0
  p['agents_size'][:, 0] = (4.5, 2.0)
  p['stop_s'] = np.full((STOP_BATCH,), np.inf, np.float32)
  res = _plan_stop(p, dict(W, red_light=WEIGHTS['red_light']),
                   cfg=PlannerConfig(terms=TERMS + ('red_light',), safety=safety))
  v, x = np.asarray(res.states[0, :, 3]), np.asarray(res.states[0, :, 0])
  assert bool(res.ok[0]) and np.isfinite(np.asarray(res.cost)).all()
  assert v.min() >= -0.05 and x.max() < 7.0 - 4.5                  # never touches the lead
