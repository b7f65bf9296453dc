"""`plan`: the batched, jitted planner entry point, and the planner's cost assembly."""
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.planner.costs import get_terms
from jaxplan.planner.dynamics import rollout, rollout_jacobian, speed_gate
from jaxplan.planner.gauss_newton import Solution, solve
from jaxplan.planner.problem import PlanContext, PlannerConfig, make_context


class PlanResult(NamedTuple):
  controls: jax.Array   # [B, T, 2] planned raw controls
  states: jax.Array     # [B, T, 4] rollout of the plan (x, y, heading, v)
  cost: jax.Array       # [B]
  converged: jax.Array  # [B] bool (False wherever ok is False)
  cost_history: jax.Array  # [B, iterations]
  ok: jax.Array = None  # [B] bool: every input of a valid entity finite, the route >= 2 points


def input_checks(ev_state, u0, agents, agents_size, agents_valid, route, speed_limit, ev_size,
                 sample_valid, xp=jnp) -> dict:
  """What `plan` needs to plan a scene, as {what is wrong: [B] bool (True = fine)}: finite EV
  state, controls, speed limit, EV size and route, a route spanning two distinct points (one
  point, or one repeated, has no direction: every Frenet term would be 0), and a finite future
  and size for every valid agent in every valid sample. Shapes as in `plan`; xp = jnp (inside
  jit) or np."""
  finite = lambda x, axes: xp.all(xp.isfinite(x), axis=axes)
  used = agents_valid[:, None, :] & sample_valid[:, :, None]          # [B, M, N]
  span = xp.max(xp.linalg.norm(route[..., :2] - route[..., :1, :2], axis=-1), axis=-1)
  return {
      'non-finite ev_state': finite(ev_state, -1),
      'non-finite initial controls u0': finite(u0, (-1, -2)),
      'non-finite speed_limit': xp.isfinite(speed_limit),
      'non-finite ev_size': finite(ev_size, -1),
      'non-finite route': finite(route, (-1, -2)),
      'route has fewer than two distinct points': span > 1e-3,
      'non-finite future of a valid agent': xp.all(finite(agents, (-1, -2)) | ~used,
                                                    axis=(-1, -2)),
      'non-finite size of a valid agent': xp.all(finite(agents_size, -1) | ~agents_valid, -1),
  }


def check_plan_inputs(ev_state, u0, agents, agents_size, agents_valid, route, speed_limit,
                      ev_size, sample_valid=None):
  """Checks `plan`'s inputs outside jit (numpy), raising ValueError that names what is wrong and
  the first bad scene. Inside jit, `plan` reports the same `input_checks` as PlanResult.ok."""
  route, agents = np.asarray(route), np.asarray(agents)
  if route.ndim != 3 or route.shape[1] < 2:
    raise ValueError(f'plan: route must be [B, R >= 2, 3], got shape {route.shape}')
  b, m = agents.shape[:2]
  sample_valid = np.ones((b, m), bool) if sample_valid is None else np.asarray(sample_valid, bool)
  checks = input_checks(np.asarray(ev_state), np.asarray(u0), agents, np.asarray(agents_size),
                        np.asarray(agents_valid, bool), route, np.asarray(speed_limit),
                        np.asarray(ev_size), sample_valid, xp=np)
  for what, ok in checks.items():
    bad = np.flatnonzero(~ok)
    if bad.size:
      raise ValueError(f'plan: {what} (scene {int(bad[0])})')


def make_residual_fn(cfg: PlannerConfig, terms=None):
  """residual_fn(controls [T, 2], (ctx, weights)) -> weighted residuals, terms in cfg order.

  `weights` maps each term name to a scalar; r = concat_i(w_i * r_i).
  """
  table = get_terms(cfg.terms if terms is None else terms)

  def residual_fn(controls, args):
    ctx, weights = args
    states = rollout(ctx.ev_state, controls, cfg.bicycle)
    return jnp.concatenate([weights[n] * t.fn(controls, states, ctx, cfg) for n, t in
                            table.items()])
  return residual_fn


def make_structured_normal_fn(cfg: PlannerConfig, terms=None):
  """Normal equations that exploit the structure of the planner's cost.

  - 'linear' rows (acc, jerk, steer, steer_rate): Jacobian and J^T J computed once per solve
    (`linear_part`) and reused at every iteration.
  - 'state' rows (speed, lane, safety, red light) depend on the state at one step each, so
    J_row = (d r / d s_t) (d s_t / d u): the first factor comes from 4 forward-mode passes (one
    per state channel, all steps at once: the rows do not overlap in time), the second from
    the closed-form `rollout_jacobian`.
  - 'general' rows: full forward-mode Jacobian through the rollout.

  Returns (linear_part(ctx, weights, T, dtype), normal_fn(u_flat, (ctx, weights, linear_part))).
  """
  table = get_terms(cfg.terms if terms is None else terms)
  groups = {k: {n: t for n, t in table.items() if t.kind == k}
            for k in ('linear', 'state', 'general')}
  groups['speed'] = {n: t for n, t in groups['state'].items() if t.speed_only}
  groups['state'] = {n: t for n, t in groups['state'].items() if not t.speed_only}

  def group_res(kind, u, states, ctx, weights):
    items = groups[kind].items()
    if not items:
      return jnp.zeros((0,), u.dtype)
    return jnp.concatenate([weights[n] * t.fn(u, states, ctx, cfg) for n, t in items])

  def linear_part(ctx, weights, num_steps, dtype):
    zero = jnp.zeros((num_steps * 2,), dtype)
    b, jvp_fn = jax.linearize(
        lambda v: group_res('linear', v.reshape(-1, 2), None, ctx, weights), zero)
    jac = jax.vmap(jvp_fn, in_axes=1, out_axes=1)(jnp.eye(num_steps * 2, dtype=dtype))
    return jac, b, jac.T @ jac

  def _speed_rows(u, states, ctx, weights):
    """Rows that read only v: J[r, (s, a)] = p_r f_t dt g_s [s <= t_r] (dv_t / da_s of the
    rollout; f_t = phi'(w_t) the forward-speed gate, `dynamics.speed_gate`), so with p_r f_t
    for p_r:

    So (J^T J)[s, s'] = dt^2 g_s g_s' sum_{t >= max(s, s')} c_t with c_t = sum_{r at t} p_r^2,
    and (J^T r)[s] = dt g_s sum_{t >= s} q_t with q_t = sum_{r at t} p_r r_r: O(T^2), no GEMM.
    """
    t_len = u.shape[0]
    r_v, jvp_fn = jax.linearize(lambda v: group_res('speed', u, states.at[:, 3].set(v), ctx,
                                                    weights), states[:, 3])
    steps = sum((t.steps(cfg, t_len, ctx.agents.shape[0]) for t in groups['speed'].values()), ())
    gate = speed_gate(ctx.ev_state, u, cfg.bicycle)[np.asarray(steps, np.int64)]
    p_v = jvp_fn(jnp.ones((t_len,), u.dtype)) * gate                # [rows]
    onehot = jnp.asarray(np.eye(t_len)[np.asarray(steps, np.int64)], u.dtype)   # [rows, T]
    c = onehot.T @ (p_v * p_v)
    q = onehot.T @ (p_v * r_v)
    tri = jnp.tril(jnp.ones((t_len, t_len), u.dtype))
    c_rev, q_rev = tri.T @ c, tri.T @ q                              # sums over t >= s
    idx = jnp.arange(t_len)
    c_max = c_rev[jnp.maximum(idx[:, None], idx[None, :])]          # [T, T]
    ga = cfg.dt * (1.0 - jnp.tanh(u[:, 0] / cfg.max_accel) ** 2)
    block = ga[:, None] * ga[None, :] * c_max
    h = jnp.zeros((t_len, 2, t_len, 2), u.dtype).at[:, 0, :, 0].set(block)
    g = jnp.zeros((t_len, 2), u.dtype).at[:, 0].set(ga * q_rev)
    return 0.5 * jnp.sum(r_v * r_v), h.reshape(2 * t_len, 2 * t_len), g.reshape(-1)

  def normal_fn(u_flat, args):
    ctx, weights, (jac_l, b_l, jtj_l) = args
    u = u_flat.reshape(-1, 2)
    t_len, m = u.shape[0], ctx.agents.shape[0]
    r_l = jac_l @ u_flat + b_l
    steps = sum((t.steps(cfg, t_len, m) for t in groups['state'].values()), ())
    read = sorted(set(steps))                                        # the steps rows read
    states, js = rollout_jacobian(ctx.ev_state, u, cfg.bicycle, read)   # [T, 4], [S, 4, T, 2]
    r_s, jvp_fn = jax.linearize(lambda s: group_res('state', u, s, ctx, weights), states)
    tangents = jnp.eye(4, dtype=u.dtype)[:, None, :] * jnp.ones((1, t_len, 1), u.dtype)
    partials = jax.vmap(jvp_fn)(tangents).T                         # [rows, 4]
    where = {t: i for i, t in enumerate(read)}
    jac_s = _select_rows(js.reshape(len(read), 4, t_len * 2), partials,
                         tuple(where[t] for t in steps))            # [rows, 2T]
    cost = 0.5 * (jnp.sum(r_l * r_l) + jnp.sum(r_s * r_s))
    jtj = jtj_l + jac_s.T @ jac_s
    jtr = jac_l.T @ r_l + jac_s.T @ r_s
    if groups['speed']:
      c_v, h_v, g_v = _speed_rows(u, states, ctx, weights)
      cost, jtj, jtr = cost + c_v, jtj + h_v, jtr + g_v
    if groups['general']:
      r_g, jvp_g = jax.linearize(
          lambda v: group_res('general', v.reshape(-1, 2),
                              rollout(ctx.ev_state, v.reshape(-1, 2), cfg.bicycle), ctx, weights),
          u_flat)
      jac_g = jax.vmap(jvp_g, in_axes=1, out_axes=1)(jnp.eye(t_len * 2, dtype=u.dtype))
      cost = cost + 0.5 * jnp.sum(r_g * r_g)
      jtj = jtj + jac_g.T @ jac_g
      jtr = jtr + jac_g.T @ r_g
    return cost, jtj, jtr

  return linear_part, normal_fn


def _select_rows(js, partials, steps):
  """J_rows[r] = partials[r] . js[steps[r]] for static indices into js, without a dense selector.

  Runs of steps that form an arithmetic progression become strided slices (a gather here is
  fused by XLA with the Jacobian's formulas and recomputes them per row: measured 10x slower).
  js [S, 4, n]; partials [rows, 4] -> [rows, n].
  """
  if not steps:
    return jnp.zeros((0, js.shape[-1]), js.dtype)
  runs, start = [], 0
  while start < len(steps):
    end = start + 1
    if end < len(steps) and steps[end] > steps[start]:
      stride = steps[end] - steps[start]
      while end < len(steps) and steps[end] - steps[end - 1] == stride:
        end += 1
    else:
      stride = 1
    runs.append((start, end, steps[start], stride))
    start = end
  out = []
  for lo, hi, first, stride in runs:
    rows = js[first:first + stride * (hi - lo):stride]                 # [run, 4, n]
    out.append(jnp.sum(partials[lo:hi, :, None] * rows, 1))
  return jnp.concatenate(out, 0)


def solve_scene(ctx: PlanContext, u0, weights, cfg: PlannerConfig, *, iterations: int,
                step_size: float, tol: float = 0.0, track_best: bool = False,
                structured: bool = True, adaptive: bool = False) -> Solution:
  """Plans one scene: u0 [T, 2] -> Solution (vmap for a batch)."""
  residual_fn = make_residual_fn(cfg)
  if not structured:
    return solve(residual_fn, u0, (ctx, weights), iterations=iterations, step_size=step_size,
                 tol=tol, damping=cfg.damping, track_best=track_best, adaptive=adaptive)
  linear_part, normal_fn = make_structured_normal_fn(cfg)
  lp = linear_part(ctx, weights, u0.shape[0], u0.dtype)
  sol = solve(lambda u, a: residual_fn(u, a[:2]), u0, (ctx, weights, lp),
              iterations=iterations, step_size=step_size, tol=tol, damping=cfg.damping,
              normal_fn=normal_fn, track_best=track_best, adaptive=adaptive)
  return sol


def plan(ev_state, u0, agents, agents_size, agents_valid, route, speed_limit, weights, *,
         cfg: PlannerConfig, ev_size, iterations: int, step_size: float, tol: float = 0.0,
         track_best: bool = False, sample_valid: Optional[jax.Array] = None,
         stop_s: Optional[jax.Array] = None, adaptive: bool = False) -> PlanResult:
  """Plans a batch of scenes against all M sampled futures.

  Args:
    ev_state: [B, 4] current EV state (x, y, heading, v), EV frame.
    u0: [B, T, 2] initial controls (accel, steer).
    agents: [B, M, N, T, 3] sampled SA futures (x, y, heading).
    agents_size: [B, N, 2] (length, width). agents_valid: [B, N] bool.
    route: [B, R, 3] reference line. speed_limit: [B].
    weights: dict term -> scalar (shared by the batch).
    cfg: PlannerConfig (static). ev_size: [B, 2].
    iterations, step_size, tol, track_best, adaptive: solver settings (cfg's train / test
      sections; adaptive: Levenberg-Marquardt step control, `gauss_newton.solve`).
    sample_valid: optional [B, M] bool. stop_s: optional [B] red-light stop arc length.

  Returns:
    PlanResult with planned controls [B, T, 2] and states [B, T, 4]. It promises a plan
    against every valid agent: where an input of a valid entity is non-finite or the route is
    degenerate, ok (and converged) is False for that scene; use `check_plan_inputs` outside
    jit to get the reason as an error.
  """
  b, m = agents.shape[:2]
  if route.shape[-2] < 2:
    raise ValueError(f'plan: route must have R >= 2 points, got shape {route.shape}')
  if sample_valid is None:
    sample_valid = jnp.ones((b, m), bool)
  if stop_s is None:
    stop_s = jnp.full((b,), jnp.inf, agents.dtype)

  def one(ev, u, ag, size, valid, rt, lim, evs, sv, ss):
    ctx = make_context(ev, evs, rt, lim, ag, size, valid, cfg, sv, ss)
    sol = solve_scene(ctx, u, weights, cfg, iterations=iterations, step_size=step_size, tol=tol,
                      track_best=track_best, adaptive=adaptive)
    return sol, rollout(ctx.ev_state, sol.u, cfg.bicycle)

  sol, states = jax.vmap(one)(ev_state, u0, agents, agents_size, agents_valid, route,
                              speed_limit, ev_size, sample_valid, stop_s)
  checks = input_checks(ev_state, u0, agents, agents_size, jnp.asarray(agents_valid, bool),
                        route, speed_limit, ev_size, jnp.asarray(sample_valid, bool))
  ok = functools.reduce(jnp.logical_and, checks.values(),
                        jnp.all(jnp.isfinite(states), axis=(-1, -2)))
  return PlanResult(sol.u, states, sol.cost, sol.converged & ok, sol.stats.cost, ok)
