import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.planner import solve


def test_linear_least_squares_solved_exactly():
  rng = np.random.default_rng(0)
  a = rng.normal(size=(30, 8))
  b = rng.normal(size=30)
  with jax.enable_x64(True):
    sol = solve(lambda x, args: args[0] @ x - args[1], jnp.zeros(8), (jnp.asarray(a), jnp.asarray(b)),
                iterations=3, step_size=1.0, damping=1e-12)
  ref = np.linalg.lstsq(a, b, rcond=None)[0]
  np.testing.assert_allclose(sol.u, ref, atol=1e-5)


def _rosenbrock(x, args):
  del args
  return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_rosenbrock_reaches_known_minimum():
  with jax.enable_x64(True):
    for alpha in (1.0, 0.5):
      sol = solve(_rosenbrock, jnp.array([-1.2, 1.0]), None, iterations=80, step_size=alpha,
                  damping=1e-6)
      np.testing.assert_allclose(sol.u, [1.0, 1.0], atol=1e-5)
      assert float(sol.cost) < 1e-10


def test_cost_non_increasing_on_a_mildly_nonlinear_problem():
  # Rosenbrock-style with weak curvature: the Gauss-Newton model is good, so steps with
  # alpha <= 1 never increase the cost.
  res = lambda x, a: jnp.stack([1.0 * (x[1] - x[0] ** 2), 1.0 - x[0], 0.3 * (x[2] - x[1])])
  with jax.enable_x64(True):
    for alpha in (1.0, 0.5, 0.2):
      sol = solve(res, jnp.array([0.3, 0.5, 0.0]), None, iterations=60, step_size=alpha,
                  damping=1e-4)
      costs = np.r_[np.asarray(sol.stats.cost), float(sol.cost)]
      assert np.all(np.diff(costs) <= 1e-12), (alpha, costs)
      assert costs[-1] < 1e-6


def test_adaptive_step_control_never_raises_the_cost_where_full_steps_diverge():
  """r(x) = atan(x) from x0 = 2: the full Gauss-Newton step x - atan(x) (1 + x^2) overshoots
  to -3.5, then further (|x| grows, the cost rises). With Levenberg-Marquardt step control the
  overshooting steps are rejected and damped until the cost falls: it reaches x = 0."""
  res = lambda x, a: jnp.arctan(x)
  with jax.enable_x64(True):
    x0 = jnp.array([2.0])
    plain = solve(res, x0, None, iterations=5, step_size=1.0, damping=1e-6)
    assert np.any(np.diff(np.asarray(plain.stats.cost)) > 0)       # the fixed step diverges
    assert abs(float(plain.u[0])) > 2.0
    lm = solve(res, x0, None, iterations=60, step_size=1.0, damping=1e-6, adaptive=True,
               tol=1e-20)
    costs = np.r_[np.asarray(lm.stats.cost), float(lm.cost)]
    assert np.all(np.diff(costs) <= 0), costs
    np.testing.assert_allclose(lm.u, [0.0], atol=1e-8)
    # DIPP's test setting returns the best iterate seen: here the start (the steps diverge)
    best = solve(res, x0, None, iterations=5, step_size=1.0, damping=1e-6, track_best=True)
    np.testing.assert_allclose(best.u, x0)
    np.testing.assert_allclose(best.cost, 0.5 * np.arctan(2.0) ** 2)
    # a well-behaved problem is solved to the same point as by the fixed step
    lin = lambda x, a: jnp.stack([x[0] + 2 * x[1] - 1.0, x[0] - x[1], 0.5 * x[1] + 2.0])
    ref = solve(lin, jnp.zeros(2), None, iterations=3, step_size=1.0, damping=1e-12)
    got = solve(lin, jnp.zeros(2), None, iterations=3, step_size=1.0, damping=1e-12,
                adaptive=True)
    np.testing.assert_allclose(got.u, ref.u, atol=1e-9)


def test_singular_system_is_damped_and_converged_problems_stop():
  # Only one of two variables appears: J^T J is singular without damping.
  res = lambda x, args: jnp.stack([x[0] - 3.0])
  sol = solve(res, jnp.zeros(2), None, iterations=20, step_size=1.0, damping=1e-4, tol=1e-6)
  assert np.all(np.isfinite(sol.u))
  np.testing.assert_allclose(sol.u[0], 3.0, atol=1e-3)
  assert bool(sol.converged)
  steps = np.asarray(sol.stats.step_norm)
  assert steps[-1] == 0.0 and np.all(sol.stats.finite_step)


def test_gradient_through_unrolled_solve_matches_finite_differences():
  def loss(p):
    sol = solve(lambda x, a: jnp.stack([a[0] * (x[1] - x[0] ** 2), a[1] - x[0]]),
                jnp.array([0.3, 0.2]), p, iterations=4, step_size=0.7, damping=1e-3)
    return jnp.sum(sol.u ** 2)
  with jax.enable_x64(True):
    p = jnp.array([3.0, 0.8])
    g = jax.grad(loss)(p)
    eps = 1e-6
    fd = [(loss(p.at[i].add(eps)) - loss(p.at[i].add(-eps))) / (2 * eps) for i in range(2)]
  np.testing.assert_allclose(g, fd, rtol=1e-6)
