"""`plan`: the batched, jitted planner entry point, and the planner's cost assembly."""
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxplan.planner.costs import get_terms
from jaxplan.planner.dynamics import rollout, rollout_jacobian
from jaxplan.planner.gauss_newton import Solution, solve
from jaxplan.planner.problem import PlanContext, PlannerConfig, make_context


class PlanResult(NamedTuple):
  controls: jax.Array   # [B, T, 2] planned raw controls
  states: jax.Array     # [B, T, 4] rollout of the plan (x, y, heading, v)
  cost: jax.Array       # [B]
  converged: jax.Array  # [B] bool
  cost_history: jax.Array  # [B, iterations]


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

  def normal_fn(u_flat, args):
    ctx, weights, (jac_l, b_l, jtj_l) = args
    u = u_flat.reshape(-1, 2)
    t_len, m = u.shape[0], ctx.agents.shape[0]
    r_l = jac_l @ u_flat + b_l
    states, js = rollout_jacobian(ctx.ev_state, u, cfg.bicycle)      # [T, 4], [T, 4, T, 2]
    js = js.reshape(t_len, 4, t_len * 2)
    r_s, jvp_fn = jax.linearize(lambda s: group_res('state', u, s, ctx, weights), states)
    tangents = jnp.eye(4, dtype=u.dtype)[:, None, :] * jnp.ones((1, t_len, 1), u.dtype)
    partials = jax.vmap(jvp_fn)(tangents).T                         # [rows, 4]
    steps = [t.steps(cfg, t_len, m) for t in groups['state'].values()]
    steps = jnp.asarray(sum(steps, ()), jnp.int32)
    jac_s = jnp.einsum('rj,rjn->rn', partials, js[steps])           # [rows, 2T]
    cost = 0.5 * (jnp.sum(r_l * r_l) + jnp.sum(r_s * r_s))
    jtj = jtj_l + jac_s.T @ jac_s
    jtr = jac_l.T @ r_l + jac_s.T @ r_s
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


def solve_scene(ctx: PlanContext, u0, weights, cfg: PlannerConfig, *, iterations: int,
                step_size: float, tol: float = 0.0, track_best: bool = False,
                structured: bool = True) -> Solution:
  """Plans one scene: u0 [T, 2] -> Solution (vmap for a batch)."""
  residual_fn = make_residual_fn(cfg)
  if not structured:
    return solve(residual_fn, u0, (ctx, weights), iterations=iterations, step_size=step_size,
                 tol=tol, damping=cfg.damping, track_best=track_best)
  linear_part, normal_fn = make_structured_normal_fn(cfg)
  lp = linear_part(ctx, weights, u0.shape[0], u0.dtype)
  sol = solve(lambda u, a: residual_fn(u, a[:2]), u0, (ctx, weights, lp),
              iterations=iterations, step_size=step_size, tol=tol, damping=cfg.damping,
              normal_fn=normal_fn, track_best=track_best)
  return sol


def plan(ev_state, u0, agents, agents_size, agents_valid, route, speed_limit, weights, *,
         cfg: PlannerConfig, ev_size, iterations: int, step_size: float, tol: float = 0.0,
         track_best: bool = False, sample_valid: Optional[jax.Array] = None,
         stop_s: Optional[jax.Array] = None) -> PlanResult:
  """Plans a batch of scenes against all M sampled futures.

  Args:
    ev_state: [B, 4] current EV state (x, y, heading, v), EV frame.
    u0: [B, T, 2] initial controls (accel, steer).
    agents: [B, M, N, T, 3] sampled SA futures (x, y, heading).
    agents_size: [B, N, 2] (length, width). agents_valid: [B, N] bool.
    route: [B, R, 3] reference line. speed_limit: [B].
    weights: dict term -> scalar (shared by the batch).
    cfg: PlannerConfig (static). ev_size: [B, 2].
    iterations, step_size, tol, track_best: solver settings (cfg's train / test sections).
    sample_valid: optional [B, M] bool. stop_s: optional [B] red-light stop arc length.

  Returns:
    PlanResult with planned controls [B, T, 2] and states [B, T, 4].
  """
  b, m = agents.shape[:2]
  if sample_valid is None:
    sample_valid = jnp.ones((b, m), bool)
  if stop_s is None:
    stop_s = jnp.full((b,), jnp.inf, agents.dtype)

  def one(ev, u, ag, size, valid, rt, lim, evs, sv, ss):
    ctx = make_context(ev, evs, rt, lim, ag, size, valid, cfg, sv, ss)
    sol = solve_scene(ctx, u, weights, cfg, iterations=iterations, step_size=step_size, tol=tol,
                      track_best=track_best)
    return sol, rollout(ctx.ev_state, sol.u, cfg.bicycle)

  sol, states = jax.vmap(one)(ev_state, u0, agents, agents_size, agents_valid, route,
                              speed_limit, ev_size, sample_valid, stop_s)
  return PlanResult(sol.u, states, sol.cost, sol.converged, sol.stats.cost)
