import functools
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.planner import PlannerConfig, make_context, project
from jaxplan.planner import costs
from jaxplan.planner.dynamics import rollout
from jaxplan.planner.plan import make_residual_fn, make_structured_normal_fn
from jaxplan.planner.gauss_newton import normal_fn_from_residual
from tests.helpers import WEIGHTS, curved_route, random_problem
from tests.planner import numpy_ref

CFG = PlannerConfig(terms=tuple(costs.COST_TERMS))


def _ctx(p, cfg=CFG, stop_s=None):
  return make_context(p['ev_state'], p['ev_size'], p['route'], p['speed_limit'], p['agents'],
                      p['agents_size'], p['agents_valid'], cfg, stop_s=stop_s)


@pytest.mark.parametrize('coarse', [1, 8])
def test_projection_matches_brute_force(coarse):
  rng = np.random.default_rng(1)
  route = curved_route().astype(np.float64)
  pts = np.c_[rng.uniform(-30, 45, 200), rng.uniform(-10, 40, 200)]
  with jax.enable_x64(True):
    proj = project(jnp.asarray(pts), jnp.asarray(route), coarse=coarse)
  for i, p in enumerate(pts):
    s, l, h = numpy_ref.project(p, route)
    assert abs(float(proj.s[i]) - s) < 1e-6 and abs(float(proj.l[i]) - l) < 1e-6
    assert abs(numpy_ref.wrap(float(proj.heading[i]) - h)) < 1e-6


@jax.jit
def _all_residuals(u, ctx):
  """Every registered term's residuals at controls u [T, 2] (one program for the three trials:
  eagerly, each of the terms' primitives compiles on its own)."""
  states = rollout(ctx.ev_state, u, CFG.bicycle)
  return {n: t.fn(u, states, ctx, CFG) for n, t in costs.COST_TERMS.items()}


def test_every_residual_matches_numpy():
  rng = np.random.default_rng(2)
  with jax.enable_x64(True):
    for trial in range(3):
      p = random_problem(rng, dtype=np.float64)
      stop_s = 25.0 if trial == 1 else None
      r = _all_residuals(jnp.asarray(p['u0']), _ctx(p, stop_s=stop_s))
      st = numpy_ref.rollout(p['ev_state'], p['u0'])
      np.testing.assert_allclose(r['speed'], st[:, 3] - p['speed_limit'], atol=1e-9)
      np.testing.assert_allclose(r['acc'], p['u0'][:, 0])
      np.testing.assert_allclose(r['jerk'], np.diff(p['u0'][:, 0]) / 0.1, atol=1e-9)
      np.testing.assert_allclose(r['steer'], p['u0'][:, 1])
      np.testing.assert_allclose(r['steer_rate'], np.diff(p['u0'][:, 1]) / 0.1, atol=1e-9)
      lane = st[1::2]
      proj = [numpy_ref.project(q, p['route']) for q in lane[:, :2]]
      np.testing.assert_allclose(r['lane_xy'], [q[1] for q in proj], atol=1e-7)
      np.testing.assert_allclose(r['lane_heading'], [numpy_ref.wrap(th - q[2]) for th, q in
                                                     zip(lane[:, 2], proj)], atol=1e-7)
      s_all = np.array([numpy_ref.project(q, p['route'])[0] for q in st[:, :2]])
      red = np.maximum(s_all - (stop_s - 3.0), 0) if stop_s is not None else np.zeros(50)
      np.testing.assert_allclose(r['red_light'], red, atol=1e-7)
      # safety: brute-force gaps, then CVaR
      key = np.array(CFG.key_times) - 1
      ev = st[key]
      ev_proj = [numpy_ref.project(q, p['route']) for q in ev[:, :2]]
      ag = p['agents'][:, :, key, :2]
      ag_proj = np.array([[[numpy_ref.project(q, p['route'])[:2] for q in row] for row in mm]
                          for mm in ag])
      gaps = numpy_ref.safety_gaps(ev[:, :2], [q[0] for q in ev_proj], [q[1] for q in ev_proj],
                                   ag, ag_proj[..., 0], ag_proj[..., 1], p['agents_valid'],
                                   np.ones(10, bool), p['ev_size'], p['agents_size'], 0.5, 5.0)
      assert gaps.max() > 0 or trial > 0   # the first random problem has an active gap
      ref = numpy_ref.cvar(gaps, 0.1, np.ones(10, bool))
      np.testing.assert_allclose(r['safety'].sum(), ref, atol=1e-7)


def test_lane_xy_residual_norm_equals_xy_error_to_foot():
  rng = np.random.default_rng(3)
  p = random_problem(rng)
  ctx = _ctx(p)
  states = rollout(ctx.ev_state, jnp.asarray(p['u0']))
  lat = costs.lane_xy_residual(None, states, ctx, CFG)
  proj = project(states[1::2, :2], ctx.route)
  # Equal up to the polyline's vertices, where the foot is clipped to a segment end (mm here).
  np.testing.assert_allclose(np.abs(lat), np.linalg.norm(states[1::2, :2] - proj.foot, axis=1),
                             atol=5e-3)


@functools.partial(jax.jit, static_argnames='cfg')
def _normal_equations(u, ctx, w, cfg):
  """(cost, J^T J, J^T r) at u [2T] from the dense forward-mode Jacobian and from the planner's
  structured path, compiled as one program (eagerly, every primitive compiles on its own)."""
  dense = normal_fn_from_residual(
      lambda v, a: make_residual_fn(cfg)(v.reshape(-1, 2), a))(u, (ctx, w))
  lin, nfn = make_structured_normal_fn(cfg)
  return dense, nfn(u, (ctx, w, lin(ctx, w, u.shape[0] // 2, u.dtype)))


@pytest.mark.parametrize('terms,safety,brake', [(tuple(costs.COST_TERMS), 'frenet', 0.0),
                                                (('speed', 'lane_xy'), 'frenet', 0.0),
                                                (('speed', 'lane_xy'), 'frenet', -3.0),
                                                (('acc', 'safety'), 'frenet', 0.0),
                                                (('acc', 'speed', 'safety'), 'circles', -3.0)])
def test_structured_normal_equations_equal_dense_jacobian(terms, safety, brake):
  """brake < 0: the plan brakes through zero speed (the forward-speed gate < 1)."""
  rng = np.random.default_rng(4)
  cfg = PlannerConfig(terms=terms, safety=safety)
  with jax.enable_x64(True):
    p = random_problem(rng, dtype=np.float64)
    p['u0'][:, 0] += brake
    ctx = _ctx(p, cfg, stop_s=20.0)
    w = {k: v * 1.3 for k, v in WEIGHTS.items()}
    dense, fast = _normal_equations(jnp.asarray(p['u0']).reshape(-1), ctx, w, cfg)
  # float64; the structured and dense paths sum the same products in other orders: rounding of
  # ~1e-16 relative to the largest entry per term summed (<= 2T = 100 terms) -> 1e-10 of it
  for d, f in zip(dense, fast):
    np.testing.assert_allclose(f, d, rtol=1e-8, atol=1e-10 * max(1.0, float(np.abs(d).max())))


def test_registry_refuses_duplicates_and_unknown_names():
  with pytest.raises(KeyError):
    costs.register_cost_term('speed', costs.speed_residual)
  with pytest.raises(ValueError, match='unknown cost term'):
    costs.get_terms(['speed', 'nope'])
