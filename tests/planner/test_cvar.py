import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.planner import PlannerConfig, make_context
from jaxplan.planner.costs import safety_residual
from jaxplan.planner import cvar
from jaxplan.planner.dynamics import rollout
from tests.helpers import crossing_problem
from tests.planner import numpy_ref


@pytest.mark.parametrize('m', [1, 5, 10, 20])
@pytest.mark.parametrize('delta', [0.1, 0.3])
def test_top_k_mean_and_residuals_match_numpy_sort(m, delta):
  top_k_mean = jax.jit(cvar.top_k_mean, static_argnums=1)     # one program per call, not one
  top_k_residuals = jax.jit(cvar.top_k_residuals, static_argnums=1)   # per primitive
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


@functools.partial(jax.jit, static_argnames='cfg')
def _safety_jit(problem, cfg, sample_valid):
  ctx = make_context(problem['ev_state'], problem['ev_size'], problem['route'],
                     problem['speed_limit'], problem['agents'], problem['agents_size'],
                     problem['agents_valid'], cfg, sample_valid=sample_valid)
  states = rollout(ctx.ev_state, problem['u0'])
  return safety_residual(None, states, ctx, cfg)


def _safety(problem, cfg=PlannerConfig(), sample_valid=None):
  """The safety residuals [K] of the problem's initial controls (one program per shape: op by
  op, each primitive compiles on its own)."""
  return np.asarray(_safety_jit(problem, cfg, sample_valid))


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


def _circle_gap_numpy(ev, ev_size, agent, size, margin, follow=None, lateral_margin=0.5,
                      along_heading=None):
  """Brute force: DIPP's circles of both vehicles, the closest pair of centres; with `follow`,
  at least the following-distance gap for an agent ahead in the EV's path, its distance along
  `along_heading` (default the EV's: the gradient holds the heading, see circle_gaps)."""
  def centres(pose, sz):
    length, width = sz
    offs = [0.0, 0.5, -0.5, 0.25, -0.25]
    use = [length >= 4, True, True, length >= 8, length >= 8]
    d = np.array([np.cos(pose[2]), np.sin(pose[2])])
    return [pose[:2] + o * (length - width) * d for o, u in zip(offs, use) if u]
  d = min(np.linalg.norm(a - b) for a in centres(ev, ev_size) for b in centres(agent, size))
  rel = agent[:2] - ev[:2]
  along = np.dot(rel, [np.cos(ev[2]), np.sin(ev[2])])
  lateral = np.dot(rel, [-np.sin(ev[2]), np.cos(ev[2])])
  if along <= -0.5 * ev_size[0]:
    return 0.0
  gap = max((ev_size[1] + size[1]) / np.sqrt(3.8) + margin - d, 0.0)
  if follow is not None and along > 0 and abs(lateral) < (ev_size[1] + size[1]) / 2 + lateral_margin:
    h = ev[2] if along_heading is None else along_heading
    ahead = np.dot(rel, [np.cos(h), np.sin(h)])
    gap = max(gap, (ev_size[0] + size[0]) / 2 + follow - ahead)
  return gap


@pytest.mark.parametrize('follow', [None, 5.0])
def test_circle_gaps_match_a_brute_force_reference_and_respect_masks(follow):
  """Plain circles, and with the following distance for agents ahead in the EV's path."""
  from jaxplan.planner.cvar import circle_gaps
  rng = np.random.default_rng(5)
  m, n, t = 3, 4, 6
  agents = np.zeros((m, n, t, 3), np.float32)
  agents[..., :2] = rng.uniform(-6, 6, (m, n, t, 2))
  agents[..., 2] = rng.uniform(-np.pi, np.pi, (m, n, t))
  sizes = np.array([[4.5, 2.0], [9.0, 2.5], [2.0, 1.0], [5.0, 2.0]], np.float32)
  valid = np.array([True, True, True, False])
  ev_size = np.array([4.8, 2.0], np.float32)
  cfg = PlannerConfig(safety='circles')
  ctx = make_context(np.zeros(4, np.float32), ev_size, np.stack(
      [np.linspace(-20, 80, 50), np.zeros(50), np.zeros(50)], -1).astype(np.float32), 10.0,
      agents, sizes, valid, cfg, sample_valid=np.array([True, True, False]))
  idx = (1, 3, 5)
  ev = np.c_[rng.uniform(-2, 2, (3, 2)), rng.uniform(-0.5, 0.5, 3)].astype(np.float32)
  gaps_fn = jax.jit(circle_gaps, static_argnums=(2, 3, 4))                 # one program, not
  got = np.asarray(gaps_fn(jnp.asarray(ev), ctx, idx, 1.0, follow))        # op by op; [K, M]
  want = np.zeros((3, m))
  for k, step in enumerate(idx):
    for s in range(2):                                     # sample 2 is padding: gap 0
      want[k, s] = max(_circle_gap_numpy(ev[k], ev_size, agents[s, j, step], sizes[j], 1.0,
                                         follow) for j in range(n) if valid[j])
  assert want.max() > 0.5 and (want == 0).any()            # both cases occur
  if follow is not None:                                   # the in-path term decides somewhere
    plain = np.asarray(gaps_fn(jnp.asarray(ev), ctx, idx, 1.0, None))
    assert (want > plain + 0.5).any()
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  # the EV's own decomposition with 2 and 5 circles, and shorter than wide (circle_gaps finds
  # the EV circle nearest to each agent circle by its position along the EV's axis)
  for ev_len, ev_wid in ((3.5, 1.8), (9.0, 2.5), (1.5, 2.0)):
    size_k = np.array([ev_len, ev_wid], np.float32)
    ctx_k = dataclasses.replace(ctx, ev_size=jnp.asarray(size_k))
    got_k = np.asarray(gaps_fn(jnp.asarray(ev), ctx_k, idx, 1.0, follow))
    want_k = np.zeros((3, m))
    for k, step in enumerate(idx):
      for s in range(2):
        want_k[k, s] = max(_circle_gap_numpy(ev[k], size_k, agents[s, j, step], sizes[j], 1.0,
                                             follow) for j in range(n) if valid[j])
    np.testing.assert_allclose(got_k, want_k, rtol=1e-5, atol=1e-5, err_msg=str(size_k))

  # Gradients w.r.t. the plan and the predictions (only the closest pair is differentiated):
  # central differences of the brute-force reference in float64. Random poses sit away from
  # ties and hinge kinks, where both sides are smooth: the error is O(h^2) ~ 1e-10.
  def ref_total(ev_, ag_):
    return sum(max(_circle_gap_numpy(ev_[k], ev_size, ag_[s, j, step], sizes[j], 1.0, follow,
                                     along_heading=ev[k, 2])
                   for j in range(n) if valid[j]) for k, step in enumerate(idx) for s in range(2))
  with jax.enable_x64(True):
    ag64 = agents.astype(np.float64)
    ctx64 = make_context(np.zeros(4), ev_size.astype(np.float64), np.stack(
        [np.linspace(-20, 80, 50), np.zeros(50), np.zeros(50)], -1), 10.0, ag64,
        sizes.astype(np.float64), valid, cfg, sample_valid=np.array([True, True, False]))
    total = lambda e, a: jnp.sum(circle_gaps(e, dataclasses.replace(ctx64, agents=a), idx, 1.0,
                                             follow))
    g_ev, g_ag = jax.jit(jax.grad(total, (0, 1)))(jnp.asarray(ev, jnp.float64), jnp.asarray(ag64))
  h = 1e-6
  ev64 = ev.astype(np.float64)
  used = np.zeros(ag64.shape, bool)                     # real samples, valid agents, used steps
  used[:2, valid, np.asarray(idx)[:, None]] = True
  assert not np.asarray(g_ag)[~used].any()              # padding, invalid agents, other steps
  for which, grad, entries in ((0, g_ev, list(np.ndindex(ev.shape))),
                               (1, g_ag, list(zip(*np.nonzero(used))))):
    base = (ev64, ag64)[which]
    fd = np.zeros(len(entries))
    for e, i in enumerate(entries):
      up, dn = base.copy(), base.copy()
      up[i] += h
      dn[i] -= h
      args = ((up, ag64), (dn, ag64)) if which == 0 else ((ev64, up), (ev64, dn))
      fd[e] = (ref_total(*args[0]) - ref_total(*args[1])) / (2 * h)
    assert np.abs(fd).max() > 0.1                            # the check has something to see
    np.testing.assert_allclose(np.asarray(grad)[tuple(np.array(entries).T)], fd, atol=1e-5)


def test_circle_gaps_rank_many_agents_and_give_ties_to_the_first():
  """20 agents (5 index bits in the ranking key), two of them identical copies: the values match
  the brute force, and the gradient reaches only the first copy (the first agent wins ties, as
  jnp.argmax would pick)."""
  from jaxplan.planner.cvar import circle_gaps
  rng = np.random.default_rng(11)
  m, n, t = 2, 20, 4
  agents = np.zeros((m, n, t, 3), np.float32)
  agents[..., :2] = rng.uniform(-8, 8, (m, n, t, 2))
  agents[..., 2] = rng.uniform(-np.pi, np.pi, (m, n, t))
  sizes = np.c_[rng.uniform(2, 10, n), rng.uniform(1, 2.5, n)].astype(np.float32)
  ev = np.zeros((2, 3), np.float32)
  agents[:, 5], sizes[5] = [1.0, 1.0, 0.3], [4.5, 2.0]      # the worst intrusion, twice
  agents[:, 12], sizes[12] = agents[:, 5], sizes[5]
  valid = np.ones(n, bool)
  ctx = make_context(np.zeros(4, np.float32), np.array([4.8, 2.0], np.float32), np.stack(
      [np.linspace(-20, 80, 50), np.zeros(50), np.zeros(50)], -1).astype(np.float32), 10.0,
      agents, sizes, valid, PlannerConfig(safety='circles'))
  idx = (1, 3)
  got = np.asarray(jax.jit(circle_gaps, static_argnums=(2, 3))(jnp.asarray(ev), ctx, idx, 1.0))
  want = np.array([[max(_circle_gap_numpy(ev[k], (4.8, 2.0), agents[s, j, step], sizes[j], 1.0)
                        for j in range(n)) for s in range(m)] for k, step in enumerate(idx)])
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  total = lambda a: jnp.sum(circle_gaps(jnp.asarray(ev), dataclasses.replace(ctx, agents=a),
                                        idx, 1.0))
  g = np.asarray(jax.jit(jax.grad(total))(ctx.agents))
  assert np.abs(g[:, 5]).max() > 0.1 and not g[:, 12].any()


def _junction_crossing(speed=10.0):
  """EV at 10 m/s on a straight route; one car crosses the route at 12 m/s at x = 35 m at
  t = 3.5 s (when the EV would be there), perpendicular: its centre is in the Frenet corridor
  only between the key times 3 s and 4 s."""
  t = 0.1 * np.arange(1, 51)
  agents = np.zeros((1, 2, 50, 3), np.float32)
  agents[0, 0, :, 0] = 35.0
  agents[0, 0, :, 1] = 12.0 * (t - 3.5)
  agents[0, 0, :, 2] = np.pi / 2
  return dict(ev_state=np.array([0.0, 0.0, 0.0, speed], np.float32),
              u0=np.zeros((50, 2), np.float32), agents=agents,
              agents_size=np.array([[4.5, 2.0], [0.0, 0.0]], np.float32),
              agents_valid=np.array([True, False]),
              route=np.stack([np.linspace(-20, 130, 301), np.zeros(301), np.zeros(301)],
                             -1).astype(np.float32),
              speed_limit=np.float32(speed), ev_size=np.array([4.8, 2.0], np.float32))


def test_circles_see_a_car_crossing_between_key_times_which_the_frenet_corridor_misses():
  import dataclasses
  import jax
  from jaxplan.eval import metrics as M
  from jaxplan.planner import plan
  from tests.helpers import WEIGHTS, batch
  p = batch(_junction_crossing(), 1)
  w = {k: jnp.asarray(v) for k, v in WEIGHTS.items() if k != 'red_light'}
  w['safety'] = 50.0
  out = {}
  for safety in ('frenet', 'circles'):
    cfg = dataclasses.replace(PlannerConfig(), safety=safety)
    r = jax.jit(lambda q: plan(q['ev_state'], q['u0'], q['agents'], q['agents_size'],
                               q['agents_valid'], q['route'], q['speed_limit'], w, cfg=cfg,
                               ev_size=q['ev_size'], iterations=50, step_size=0.2, tol=1e-2))(p)
    hit, _ = M.collision(r.states, jnp.asarray(p['ev_size']), jnp.asarray(p['agents'][:, 0]),
                         jnp.asarray(p['agents_size']), jnp.asarray(p['agents_valid'])[:, :, None]
                         & jnp.ones((1, 1, 50), bool), 'box')
    out[safety] = (bool(hit[0]), float(r.states[0, 34, 0]))
  assert out['frenet'][0], out            # the paper's corridor never sees it: drives into it
  assert not out['circles'][0], out       # ours yields (or clears the crossing in time)
