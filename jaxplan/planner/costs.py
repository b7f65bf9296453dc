"""Cost residuals. Each term is a pure function (controls, states, ctx, cfg) -> [T_i].

controls [T, 2] raw (accel, steer); states [T, 4] = rollout(ctx.ev_state, controls);
ctx a `PlanContext`; cfg a `PlannerConfig`. The cost is J = 1/2 sum_i ||w_i r_i||^2.

The regularisers (acc, jerk, steer, steer_rate) act on the raw controls u. Inside the bounds the
raw and physical controls agree (tanh is the identity to first order); beyond them the residual
keeps growing, so u never drifts into the saturated region where gradients vanish. It also makes
these rows linear in u with a constant Jacobian, which `plan.make_structured_normal_fn` exploits (`CostTerm.kind`).
"""
from typing import Callable, NamedTuple, Optional

import jax.numpy as jnp

from jaxplan.planner import cvar
from jaxplan.planner.dynamics import smooth_wrap_angle
from jaxplan.planner.frenet import project
from jaxplan.planner.indexing import take_steps


class CostTerm(NamedTuple):
  """A residual term and what the solver may assume about it.

  kind:
    'linear': affine in the controls (constant Jacobian, computed once per solve);
    'state': ignores the controls and each row depends on the state at one step only, given by
      steps(cfg, T, M) -> tuple of 0-based step indices, one per row (the solver then needs
      only 4 forward-mode passes, one per state channel, for all rows at once); with
      speed_only the rows read only v, and their J^T J has a closed form (no matrix product);
    'general': anything else (full forward-mode Jacobian).
  """
  fn: Callable                      # (controls, states, ctx, cfg) -> [T_i]
  kind: str = 'general'
  steps: Optional[Callable] = None  # for kind 'state'
  speed_only: bool = False          # 'state' rows that read only the speed channel v


def speed_residual(controls, states, ctx, cfg):
  """r_t = v_t - v_limit, t = 1..T. [T]"""
  del controls, cfg
  return states[:, 3] - ctx.speed_limit


def acc_residual(controls, states, ctx, cfg):
  """r_t = u_a,t (raw acceleration). [T]"""
  del states, ctx, cfg
  return controls[:, 0]


def jerk_residual(controls, states, ctx, cfg):
  """r_t = (u_a,t+1 - u_a,t) / dt. [T-1]"""
  del states, ctx
  return jnp.diff(controls[:, 0]) / cfg.dt


def steer_residual(controls, states, ctx, cfg):
  """r_t = u_delta,t (raw steer). [T]"""
  del states, ctx, cfg
  return controls[:, 1]


def steer_rate_residual(controls, states, ctx, cfg):
  """r_t = (u_delta,t+1 - u_delta,t) / dt. [T-1]"""
  del states, ctx
  return jnp.diff(controls[:, 1]) / cfg.dt


def _lane_steps(states, cfg):
  return states[cfg.lane_stride - 1::cfg.lane_stride]


def lane_xy_residual(controls, states, ctx, cfg):
  """r_t = l_t, the signed lateral offset of p_t from the route, every lane_stride-th step.

  This is DIPP's lane_xy term, the xy error to the route, written as one row instead of two:
  p - foot(p) = l n with n the route normal, so ||p - foot||^2 = l^2 and the two Gauss-Newton
  systems are identical (J_xy^T J_xy = J_l^T J_l). The foot is the projection onto the polyline,
  not DIPP's nearest sampled point, so there is no along-track discretisation error.
  [T / stride]
  """
  del controls
  st = _lane_steps(states, cfg)
  return project(st[:, :2], ctx.route).l


def lane_heading_residual(controls, states, ctx, cfg):
  """r = wrap(theta_t - theta_route(foot)) every lane_stride-th step (wrapped, unlike DIPP)."""
  del controls
  st = _lane_steps(states, cfg)
  proj = project(st[:, :2], ctx.route)
  return smooth_wrap_angle(st[:, 2] - proj.heading)


def red_light_residual(controls, states, ctx, cfg):
  """r_t = max(s_t - (s_stop - stop_margin), 0) along the route; 0 without a stop line. [T]"""
  del controls
  proj = project(states[:, :2], ctx.route)
  active = jnp.isfinite(ctx.stop_s)
  stop = jnp.where(active, ctx.stop_s, 0.0) - cfg.stop_margin
  return jnp.where(active, jnp.maximum(proj.s - stop, 0.0), 0.0)


def safety_residual(controls, states, ctx, cfg):
  """Empirical-CVaR safety rows [K]: per safety step the mean of the k worst gaps over the
  samples; the gap model is cfg.safety (see `cvar`: 'frenet' at the key times, 'circles' every
  safety_stride-th step)."""
  del controls
  idx = _safety_rows(cfg, states.shape[0], ctx.agents.shape[0])
  st = take_steps(states, idx, 0)
  if cfg.safety == 'circles':
    gaps = cvar.circle_gaps(st, ctx, idx, cfg.circle_margin, cfg.safety_margin,
                            cfg.lateral_margin)
  else:
    proj = project(st[:, :2], ctx.route)
    gaps = cvar.safety_gaps(st[:, :2], proj.s, proj.l, ctx, idx, cfg.lateral_margin,
                            cfg.safety_margin)
  return cvar.top_k_residuals(gaps, cfg.cvar_delta, ctx.sample_valid)


def _every_step(cfg, num_steps, num_samples):
  del cfg, num_samples
  return tuple(range(num_steps))


def _lane_rows(cfg, num_steps, num_samples):
  del num_samples
  return tuple(range(cfg.lane_stride - 1, num_steps, cfg.lane_stride))


def _safety_rows(cfg, num_steps, num_samples):
  del num_samples
  if cfg.safety == 'circles':
    return tuple(range(cfg.safety_stride - 1, num_steps, cfg.safety_stride))
  return tuple(t - 1 for t in cfg.key_times)


COST_TERMS = {
    'speed': CostTerm(speed_residual, 'state', _every_step, speed_only=True),
    'acc': CostTerm(acc_residual, 'linear'),
    'jerk': CostTerm(jerk_residual, 'linear'),
    'steer': CostTerm(steer_residual, 'linear'),
    'steer_rate': CostTerm(steer_rate_residual, 'linear'),
    'lane_xy': CostTerm(lane_xy_residual, 'state', _lane_rows),
    'lane_heading': CostTerm(lane_heading_residual, 'state', _lane_rows),
    'red_light': CostTerm(red_light_residual, 'state', _every_step),
    'safety': CostTerm(safety_residual, 'state', _safety_rows),
}


def register_cost_term(name: str, fn: Callable, kind: str = 'general',
                       steps: Optional[Callable] = None):
  """Adds a term to the name registry used by configs; refuses duplicates."""
  if name in COST_TERMS:
    raise KeyError(f'cost term {name!r} already registered; known: {sorted(COST_TERMS)}')
  if kind not in ('linear', 'state', 'general') or (kind == 'state') != (steps is not None):
    raise ValueError(f'cost term {name!r}: kind must be linear/state/general, steps only for state')
  COST_TERMS[name] = CostTerm(fn, kind, steps)


def get_terms(names) -> dict:
  """Looks terms up by name, raising with the known names on a miss."""
  out = {}
  for n in names:
    if n not in COST_TERMS:
      raise ValueError(f'unknown cost term {n!r}; known: {sorted(COST_TERMS)}')
    out[n] = COST_TERMS[n]
  return out
