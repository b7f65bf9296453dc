"""Damped Gauss-Newton with a fixed step under `lax.scan`, differentiable by unrolling.

`solve(residual_fn, u0, args, ...)` minimises J(u) = 1/2 ||r(u, args)||^2. Each iteration forms the
normal equations (J^T J + lambda I) du = -J^T r by Cholesky and steps u <- u + alpha du. The
iteration count is fixed (shapes are static, reverse mode works, vmap costs nothing extra);
a problem that has converged stops changing through a mask.

Convergence (Theseus semantics, as DIPP's test setting): converged once |J_prev - J| < tol.
Damping is Levenberg-style, lambda = damping * (mean diag(J^T J) + 1), so a switched-off term
never makes the system singular (DIPP's singular-Cholesky failure); a non-finite step is replaced
by zero and reported in the stats instead of raising.

The linear solve has a custom VJP (`spd_solve`) that reuses the Cholesky factor in the backward
pass, so reverse mode (grad, vjp) is supported and fast; forward mode (jvp, jacfwd) through
`solve` is not.

Gradients: unrolled through every iteration (valid at any iteration count, as in training with 2
iterations). Implicit differentiation would only be valid at a converged stationary point and
would give zero gradient w.r.t. the initial guess u0, which the paper trains; so it is not used.
"""
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp


class SolveStats(NamedTuple):
  """Per-iteration diagnostics, each [iterations]."""
  cost: jax.Array        # cost at the iterate the step started from
  step_norm: jax.Array   # ||alpha du|| actually applied (0 once converged)
  converged: jax.Array   # bool, converged before this step
  finite_step: jax.Array  # bool, the linear solve gave a finite step


class Solution(NamedTuple):
  u: jax.Array           # solution, same shape as u0
  cost: jax.Array        # [] cost at u
  converged: jax.Array   # [] bool
  stats: SolveStats


@jax.custom_vjp
def spd_solve(a, b):
  """x = a^{-1} b for symmetric positive definite a [n, n], b [n], by Cholesky.

  The custom VJP reuses the factor: b_bar = a^{-1} x_bar and a_bar = -sym(b_bar x^T), one more
  pair of triangular solves with a vector, instead of differentiating the factorisation (whose
  matrix-valued triangular solves dominated the backward pass on CPU).
  """
  return _spd_solve_fwd(a, b)[0]


def _spd_solve_fwd(a, b):
  chol = jnp.linalg.cholesky(a)
  x = jax.scipy.linalg.cho_solve((chol, True), b)
  return x, (chol, x)


def _spd_solve_bwd(res, x_bar):
  chol, x = res
  b_bar = jax.scipy.linalg.cho_solve((chol, True), x_bar)
  a_bar = -0.5 * (jnp.outer(b_bar, x) + jnp.outer(x, b_bar))
  return a_bar, b_bar


spd_solve.defvjp(_spd_solve_fwd, _spd_solve_bwd)


def normal_fn_from_residual(residual_fn: Callable) -> Callable:
  """Builds normal_fn(u_flat, args) -> (cost, J^T J, J^T r) with a forward-mode Jacobian."""
  def normal_fn(u_flat, args):
    r, jvp_fn = jax.linearize(lambda v: residual_fn(v, args), u_flat)
    jac = jax.vmap(jvp_fn, in_axes=1, out_axes=1)(jnp.eye(u_flat.shape[0], dtype=u_flat.dtype))
    return 0.5 * jnp.sum(r * r), jac.T @ jac, jac.T @ r
  return normal_fn


def solve(residual_fn: Callable, u0, args=None, *, iterations: int, step_size: float = 1.0,
          tol: float = 0.0, damping: float = 1e-6, normal_fn: Optional[Callable] = None,
          track_best: bool = False, adaptive: bool = False) -> Solution:
  """Minimises 1/2 ||residual_fn(u, args)||^2 from u0.

  Args:
    residual_fn: (u, args) -> residuals [K]; u has u0's shape.
    u0: initial guess, any shape (flattened internally) [n].
    args: pytree passed through to residual_fn / normal_fn.
    iterations: fixed number of GN steps (static).
    step_size: alpha in u <- u + alpha du.
    tol: converged when the cost changes by less than tol between iterations (0 disables).
    damping: relative Levenberg damping.
    normal_fn: optional (u_flat, args) -> (cost, J^T J [n, n], J^T r [n]) exploiting structure;
      by default built from residual_fn with a forward-mode Jacobian.
    track_best: return the lowest-cost iterate seen instead of the last (DIPP's test setting).
    adaptive: Levenberg-Marquardt step control (`_adaptive_solve`): a step that raises the cost
      is undone and the damping raised, an accepted one lowers it again; the cost never rises.

  Returns:
    Solution(u, cost, converged, stats).
  """
  shape = u0.shape
  flat_res = lambda v, a: residual_fn(v.reshape(shape), a)
  if normal_fn is None:
    normal_fn = normal_fn_from_residual(flat_res)
  u = u0.reshape(-1)
  n = u.shape[0]
  eye = jnp.eye(n, dtype=u.dtype)

  def step(carry, _):
    u, prev_cost, done, best_u, best_cost = carry
    cost, jtj, jtr = normal_fn(u, args)
    done = done | (jnp.abs(prev_cost - cost) < tol)
    better = cost < best_cost
    best_u = jnp.where(better, u, best_u)
    best_cost = jnp.where(better, cost, best_cost)
    lam = damping * (jnp.trace(jtj) / n + 1.0)
    du = -spd_solve(jtj + lam * eye, jtr)
    finite = jnp.all(jnp.isfinite(du))
    du = jnp.where(finite & ~done, step_size * du, 0.0)
    stats = (cost, jnp.sqrt(jnp.sum(du * du)), done, finite)
    return (u + du, cost, done, best_u, best_cost), stats

  inf = jnp.asarray(jnp.inf, u.dtype)
  if adaptive:
    u, cost, done, stats = _adaptive_solve(flat_res, normal_fn, u, args, iterations, step_size,
                                           tol, damping)
    return Solution(u.reshape(shape), cost, done, stats)
  init = (u, inf, jnp.asarray(False), u, inf)
  (u, _, done, best_u, best_cost), stats = jax.lax.scan(step, init, None, length=iterations)
  r = flat_res(u, args)
  cost = 0.5 * jnp.sum(r * r)
  if track_best:
    better = cost < best_cost
    u = jnp.where(better, u, best_u)
    cost = jnp.where(better, cost, best_cost)
  return Solution(u.reshape(shape), cost, done, SolveStats(*stats))


# Levenberg-Marquardt step control: factors on the damping after a rejected / accepted step, and
# its largest multiple of `damping` (a step that many times damped is ~ a tiny gradient step).
REJECT_FACTOR, ACCEPT_FACTOR, MAX_SCALE = 10.0, 0.1, 1e8


def _adaptive_solve(flat_res, normal_fn, u, args, iterations, step_size, tol, damping):
  """The damped Gauss-Newton loop with Levenberg-Marquardt step control.

  Each iteration evaluates the normal equations once, at the candidate u_acc + alpha du of the
  previous iteration: if its cost is not above the accepted iterate's, it becomes the accepted
  iterate and the damping scale falls 10x (not below 1: `damping` itself); otherwise the
  candidate is dropped, the accepted iterate's normal equations (kept in the carry, no
  re-evaluation) are solved again with 10x the damping. So the cost never rises and a step
  that overshoots a kink of the cost (a circle pair or a CVaR sample switching) is shortened
  instead of taken: the fixed-step loop can cycle between two sides of such a kink until its
  iteration limit. Converged once an accepted step changes the cost by less than tol.
  Same cost per iteration as the fixed-step loop. Returns (u, cost, converged, SolveStats).
  """
  n = u.shape[0]
  eye = jnp.eye(n, dtype=u.dtype)

  def step(carry, _):
    u_acc, cost_acc, jtj_acc, jtr_acc, du, scale, done = carry
    cand = u_acc + du
    cost, jtj, jtr = normal_fn(cand, args)
    accept = (cost <= cost_acc) & jnp.isfinite(cost)
    done = done | (accept & (jnp.abs(cost_acc - cost) < tol))
    pick = lambda a, b: jnp.where(accept, a, b)
    u_acc, cost_acc = pick(cand, u_acc), pick(cost, cost_acc)
    jtj_acc, jtr_acc = pick(jtj, jtj_acc), pick(jtr, jtr_acc)
    scale = jnp.clip(scale * pick(ACCEPT_FACTOR, REJECT_FACTOR), 1.0, MAX_SCALE)
    lam = scale * damping * (jnp.trace(jtj_acc) / n + 1.0)
    new = -spd_solve(jtj_acc + lam * eye, jtr_acc)
    finite = jnp.all(jnp.isfinite(new))
    new = jnp.where(finite & ~done, step_size * new, 0.0)
    stats = (cost_acc, jnp.sqrt(jnp.sum(new * new)), done, finite)
    return (u_acc, cost_acc, jtj_acc, jtr_acc, new, scale, done), stats

  inf = jnp.asarray(jnp.inf, u.dtype)
  init = (u, inf, jnp.zeros((n, n), u.dtype), jnp.zeros((n,), u.dtype), jnp.zeros_like(u),
          jnp.asarray(1.0, u.dtype), jnp.asarray(False))
  (u_acc, cost_acc, _, _, du, _, done), stats = jax.lax.scan(step, init, None,
                                                             length=iterations)
  cand = u_acc + du                  # the last step, kept only if it does not raise the cost
  r = flat_res(cand, args)
  cost = 0.5 * jnp.sum(r * r)
  keep = cost <= cost_acc
  return (jnp.where(keep, cand, u_acc), jnp.where(keep, cost, cost_acc), done,
          SolveStats(*stats))
