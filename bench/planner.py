"""Planner speed: plans per second by batch size, samples and iterations; optimistix side by side.

Run: python bench/planner.py [--quick]   -> bench/results/planner.md
"""
import argparse
import functools
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import equinox as eqx  # noqa: E402  (optimistix dependency)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

from bench.common import header, table, time_jitted, write  # noqa: E402
from jaxplan.planner import PlannerConfig, make_context, plan  # noqa: E402
from jaxplan.planner.dynamics import rollout  # noqa: E402
from jaxplan.planner.examples import batch, random_problem  # noqa: E402
from jaxplan.planner.plan import make_residual_fn  # noqa: E402

CFG = PlannerConfig()
UNDAMPED = PlannerConfig(damping=0.0)   # for the like-for-like optimistix comparison
W = dict(speed=1.0, acc=1.0, jerk=1.0, steer=1.0, steer_rate=1.0, lane_xy=2.0, lane_heading=10.0,
         safety=10.0)


def problems(b, m, seed=0):
  rng = np.random.default_rng(seed)
  probs = [random_problem(rng, num_samples=m, num_agents=10) for _ in range(min(b, 16))]
  return {k: np.stack([probs[i % len(probs)][k] for i in range(b)]) for k in probs[0]}


def plan_fn(iterations, step_size, tol, cfg=CFG):
  def f(p, w):
    return plan(p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'],
                p['route'], p['speed_limit'], w, cfg=cfg, ev_size=p['ev_size'],
                iterations=iterations, step_size=step_size, tol=tol).controls
  return f


def train_fwd_bwd(p, w, cfg=CFG):
  def loss(u0, agents, w):
    r = plan(p['ev_state'], u0, agents, p['agents_size'], p['agents_valid'], p['route'],
             p['speed_limit'], w, cfg=cfg, ev_size=p['ev_size'], iterations=2, step_size=0.4)
    return jnp.mean(r.states[..., :2] ** 2)
  return jax.grad(loss, argnums=(0, 1, 2))(p['u0'], p['agents'], w)


class AlphaGN(optx.AbstractGaussNewton):
  """optimistix Gauss-Newton with a fixed step alpha and normal-equation Cholesky."""
  rtol: float
  atol: float
  norm: callable
  descent: optx.NewtonDescent
  search: optx.LearningRate
  verbose: callable

  def __init__(self, alpha):
    self.rtol = 0.0
    self.atol = 0.0
    self.norm = optx.max_norm
    self.descent = optx.NewtonDescent(linear_solver=lx.Normal(lx.Cholesky()))
    self.search = optx.LearningRate(alpha)
    self.verbose = lambda **kw: None


def optimistix_fn(iterations, step_size):
  residual_fn = make_residual_fn(CFG)

  def one(ev, u0, ag, size, valid, route, lim, evs):
    ctx = make_context(ev, evs, route, lim, ag, size, valid, CFG)
    sol = optx.least_squares(lambda u, a: residual_fn(u, a), AlphaGN(step_size), u0,
                             args=(ctx, W), max_steps=iterations + 1, throw=False,
                             options={'jac': 'fwd'})
    return sol.value

  def f(p, w):
    del w
    return jax.vmap(one)(p['ev_state'], p['u0'], p['agents'], p['agents_size'],
                         p['agents_valid'], p['route'], p['speed_limit'], p['ev_size'])
  return f


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--quick', action='store_true', help='fewer configurations')
  ap.add_argument('--out', default='bench/results/planner.md')
  args = ap.parse_args()
  batches = (1, 32) if args.quick else (1, 32, 256)
  samples = (10,) if args.quick else (1, 10, 20)
  w = {k: jnp.float32(v) for k, v in W.items()}
  rows = []
  for b in batches:
    for m in samples:
      p = problems(b, m)
      for name, iters, alpha, tol in (('train', 2, 0.4, 0.0), ('test', 50, 0.2, 1e-2)):
        c, med, best = time_jitted(plan_fn(iters, alpha, tol), p, w)
        rows.append((b, m, f'{name} ({iters} it)', f'{c:.1f}', f'{med * 1e3:.2f}',
                     f'{med * 1e3 / b:.3f}', f'{b / med:.0f}'))
        print(rows[-1], flush=True)
  text = header('Planner benchmark (jaxplan.planner.plan, CPU)')
  text += ('Random problems on a curved route (`jaxplan.planner.examples.random_problem`, N=10 '
           'agents, T=50, route of 300 points), default terms incl. CVaR safety (delta 0.1), '
           'float32, jitted, vmapped over B. Median of repeated calls after compilation.\n\n')
  text += table(('B', 'M', 'setting', 'compile s', 'ms / call', 'ms / plan', 'plans / s'), rows)

  # Train step: forward + backward through 2 GN iterations, B=32, M=10.
  p = problems(32, 10)
  c, med, _ = time_jitted(train_fwd_bwd, p, w)
  text += (f'\nTrain setting forward + backward (grads w.r.t. u0, SA samples and weights), B=32, '
           f'M=10: {med * 1e3:.1f} ms per call, **{med * 1e3 / 32:.3f} ms per plan** '
           f'(compile {c:.1f} s).\n')

  # The two safety gap models (planner.safety): the paper's corridor at 10 key times vs circles
  # against every agent every 2nd step (25 rows).
  gap_rows = []
  for safety in ('frenet', 'circles'):
    cfg = PlannerConfig(safety=safety)
    for b in (1, 32):
      p = problems(b, 10)
      _, med, _ = time_jitted(plan_fn(50, 0.2, 1e-2, cfg), p, w)
      _, fb, _ = time_jitted(functools.partial(train_fwd_bwd, cfg=cfg), p, w)
      gap_rows.append((safety, b, f'{med * 1e3 / b:.3f}', f'{fb * 1e3 / b:.3f}'))
      print(gap_rows[-1], flush=True)
  text += ('\n## Safety gap models (M = 10)\n\n`frenet`: the paper\'s corridor, 10 rows; '
           '`circles`: every agent, every 2nd step (25 rows), DIPP\'s circle decomposition.\n\n')
  text += table(('safety', 'B', 'test (50 it) ms / plan', 'train fwd + bwd ms / plan'), gap_rows)

  # Side by side with optimistix on the identical residual function.
  cmp_rows = []
  for b in (1, 32):
    p = problems(b, 10)
    for iters, alpha in ((2, 0.4), (50, 0.2)):
      c1, ours, _ = time_jitted(plan_fn(iters, alpha, 0.0, UNDAMPED), p, w)
      c2, theirs, _ = time_jitted(optimistix_fn(iters, alpha), p, w)
      u_ours = jax.jit(plan_fn(iters, alpha, 0.0, UNDAMPED))(p, w)
      u_opt = jax.jit(optimistix_fn(iters, alpha))(p, w)
      diff = float(jnp.max(jnp.abs(u_ours - u_opt)))
      cmp_rows.append((b, iters, f'{ours * 1e3 / b:.3f}', f'{theirs * 1e3 / b:.3f}',
                       f'{theirs / ours:.1f}x', f'{diff:.1e}'))
      print(cmp_rows[-1], flush=True)
  text += ('\n## Side by side with optimistix 0.1.0\n\nSame residual function '
           '(`make_residual_fn`), same fixed step and iteration count (`max_steps` = iterations + 1: '
           'optimistix\'s first step only evaluates the residual), '
           'rtol = atol = 0), `lx.Normal(lx.Cholesky())`, forward-mode Jacobian, no damping on either '
           'side (ours runs with `damping=0` here). The last column is the largest difference in '
           'the planned controls (float32 rounding, amplified over the iterations by the '
           'non-smooth safety term).\n\n')
  text += table(('B', 'iterations', 'ours ms / plan', 'optimistix ms / plan', 'ratio',
                 'max |u_ours - u_optx|'), cmp_rows)
  write(args.out, text)


if __name__ == '__main__':
  main()
