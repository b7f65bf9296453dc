"""Register a new cost term and plan with it.

    python examples/custom_cost_term.py

A cost term is a pure function (controls [T, 2], states [T, 4], ctx, cfg) -> residual rows; the
planner minimises 1/2 sum_i ||w_i r_i||^2 over all terms named in `PlannerConfig.terms`. Here:
a soft speed cap, r_t = relu(v_t - cap), on a hand-made free road (an EV at 10 m/s, the
predicted agents waiting at the kerb; `jaxplan.planner.examples.crossing_problem`). The planner is the same function
with one more name in `terms` and one more weight; nothing else changes.
"""
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from configs import default  # noqa: E402
from jaxplan.planner import PlannerConfig, plan, register_cost_term  # noqa: E402
from jaxplan.planner.examples import crossing_problem  # noqa: E402

CAP = 6.0   # m/s


def speed_cap_residual(controls, states, ctx, cfg):
  """r_t = max(v_t - CAP, 0), t = 1..T: zero below the cap, linear above it. [T]"""
  del controls, ctx, cfg
  return jax.nn.relu(states[:, 3] - CAP)


# kind 'state': each row reads the state at one step (the solver then needs only 4 forward-mode
# passes for its Jacobian); `steps` names that step per row
register_cost_term('speed_cap', speed_cap_residual, kind='state',
                   steps=lambda cfg, num_steps, num_samples: tuple(range(num_steps)))


def main():
  c = default.get_config()
  weights = {**dict(c.planner.default_weights), **dict(c.planner.fixed_weights)}
  problem = {k: v[None] for k, v in crossing_problem(num_samples=10, num_crossing=0).items()}

  results = {}
  for name, terms, w in (('default terms', c.planner.terms, weights),
                         ('+ speed_cap (w = 5)', tuple(c.planner.terms) + ('speed_cap',),
                          {**weights, 'speed_cap': 5.0})):
    cfg = dataclasses.replace(PlannerConfig.from_config(c.planner), terms=tuple(terms))
    w = {k: jnp.float32(v) for k, v in w.items() if k in cfg.terms}
    run = jax.jit(lambda p, w, cfg=cfg: plan(
        p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'], p['route'],
        p['speed_limit'], w, cfg=cfg, ev_size=p['ev_size'], iterations=50, step_size=0.2,
        tol=1e-2))
    res = run(problem, w)
    v = np.asarray(res.states[0, :, 3])
    results[name] = v
    print(f'{name:22s} speed at 5 s {v[-1]:5.2f} m/s (mean {v.mean():5.2f}), distance in 5 s '
          f'{float(res.states[0, -1, 0] - problem["ev_state"][0, 0]):5.1f} m, '
          f'converged {bool(res.converged[0])}')
  return results


if __name__ == '__main__':
  main()
