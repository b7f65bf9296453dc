import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.planner.dynamics import BicycleParams, rollout, rollout_jacobian, wrap_angle
from tests.planner import numpy_ref


def test_constant_accel_straight_line_matches_closed_form():
  p = BicycleParams()
  a, v0, t = 1.5, 4.0, 50
  st = np.asarray(rollout(jnp.array([0., 0., 0., v0]), jnp.tile(jnp.array([[a, 0.]]), (t, 1)), p))
  phys = p.max_accel * np.tanh(a / p.max_accel)
  k = np.arange(1, t + 1)
  np.testing.assert_allclose(st[:, 3], v0 + phys * p.dt * k, rtol=1e-5)
  np.testing.assert_allclose(st[:, 0], v0 * p.dt * k + phys * p.dt ** 2 * k * (k + 1) / 2, rtol=1e-5)
  np.testing.assert_allclose(st[:, 1], 0.0, atol=1e-6)


def test_constant_steer_gives_circle_of_known_radius():
  p = BicycleParams()
  v, steer_raw, t = 8.0, 0.2, 50
  with jax.enable_x64(True):
    st = np.asarray(rollout(jnp.array([0., 0., 0., v]), jnp.tile(jnp.array([[0., steer_raw]]), (t, 1)), p))
  delta = p.max_steer * np.tanh(steer_raw / p.max_steer)
  omega_dt = v * np.tan(delta) / p.wheelbase * p.dt
  # The points are the vertices of a regular polygon: chord v dt, turn omega dt per step.
  radius = v * p.dt / (2 * np.sin(omega_dt / 2))
  # centre: least-squares circle fit
  xy = st[:, :2]
  a_mat = np.c_[2 * xy, np.ones(len(xy))]
  sol, *_ = np.linalg.lstsq(a_mat, np.sum(xy ** 2, 1), rcond=None)
  centre = sol[:2]
  dist = np.linalg.norm(xy - centre, axis=1)
  np.testing.assert_allclose(dist, radius, rtol=1e-9)
  # and the continuous-time radius L / tan(delta) to first order in dt
  assert abs(radius - p.wheelbase / np.tan(delta)) / radius < 1e-3


def test_rollout_matches_numpy_loop_and_jacobian_matches_autodiff():
  """Driving, and braking through zero (the integrated speed goes negative, the forward speed
  stays above -reverse_eps): states match a numpy loop, the closed-form Jacobian jacfwd."""
  rng = np.random.default_rng(0)
  with jax.enable_x64(True):
    for brake in (0.0, 0.0, 0.0, -2.5, -4.0):
      u = rng.normal(size=(50, 2)) * [3.0, 0.4] + [brake, 0.0]
      s0 = np.array([1.0, -2.0, 0.7, rng.uniform(0, 15) if brake == 0 else rng.uniform(0, 4)])
      st, jac = rollout_jacobian(jnp.asarray(s0), jnp.asarray(u))
      np.testing.assert_allclose(st, numpy_ref.rollout(s0, u), atol=1e-10)
      np.testing.assert_allclose(rollout(jnp.asarray(s0), jnp.asarray(u)), st, atol=1e-10)
      ref = jax.jacfwd(rollout, 1)(jnp.asarray(s0), jnp.asarray(u))
      np.testing.assert_allclose(jac, ref, atol=1e-9)
      if brake:
        assert np.asarray(st)[:, 3].min() > -BicycleParams().reverse_eps
        assert np.asarray(st)[:, 3].min() < 0.01                 # it really stopped


def test_rollout_jacobian_at_chosen_steps_is_those_rows_of_the_full_one():
  """The planner asks for the Jacobian at the steps its rows read only (evenly spaced, or
  not): the same numbers as the full Jacobian's rows, the same states."""
  rng = np.random.default_rng(1)
  with jax.enable_x64(True):
    u = jnp.asarray(rng.normal(size=(50, 2)) * [3.0, 0.4] + [-1.0, 0.0])
    s0 = jnp.asarray([0.5, 1.0, -0.3, 3.0])
    st, full = rollout_jacobian(s0, u)
    for steps in ((1, 3, 5, 49), (0, 2, 5, 9, 14, 49), (7,)):
      st_s, part = rollout_jacobian(s0, u, steps=steps)
      np.testing.assert_allclose(st_s, st, atol=1e-12)
      np.testing.assert_allclose(part, np.asarray(full)[list(steps)], atol=1e-12)


def test_forward_speed_is_c1_bounded_below_and_keeps_a_gradient_at_a_stop():
  from jaxplan.planner.dynamics import forward_speed
  eps = 0.05
  with jax.enable_x64(True):         # autodiff of w * gate cancels ~|w| / eps digits in float32
    w = jnp.asarray([-100.0, -1.0, -eps, -1e-4, 0.0, 1e-4, 2.0], jnp.float64)
    v, dv = forward_speed(w, eps)
    auto = jax.vmap(jax.grad(lambda x: forward_speed(x, eps)[0]))(w)
  np.testing.assert_allclose(v[4:], w[4:])                         # unchanged when driving
  assert np.all(np.asarray(v) > -eps) and np.all(np.diff(np.asarray(v)) > 0)
  np.testing.assert_allclose(dv, auto, rtol=1e-9)
  np.testing.assert_allclose(dv[3:6], 1.0, atol=1e-2)              # continuous slope 1 at 0
  assert float(dv[1]) == pytest.approx(1 / (1 + 1 / eps) ** 2)    # polynomial, not 0


def test_controls_are_bounded_smoothly():
  st = rollout(jnp.array([0., 0., 0., 0.]), jnp.full((10, 2), 100.0))
  acc = np.diff(np.r_[0.0, np.asarray(st[:, 3])]) / 0.1
  assert np.all(acc <= 5.0 + 1e-4)
  g = jax.grad(lambda u: rollout(jnp.zeros(4), u)[-1, 3])(jnp.full((10, 2), 8.0))
  assert np.all(np.asarray(g[:, 0]) > 0)   # no dead gradient beyond the bound


@pytest.mark.parametrize('a', [-7.0, -np.pi, 0.0, 3.5, np.pi, 9.0])
def test_wrap_angle_range(a):
  w = float(wrap_angle(jnp.asarray(a)))
  assert -np.pi - 1e-6 <= w < np.pi  # float32 pi rounds up
  assert abs(np.sin(w) - np.sin(a)) < 1e-6 and abs(np.cos(w) - np.cos(a)) < 1e-6
