"""The kinematic bicycle model: the only one in the project.

The planner, the losses, the metrics and the closed-loop simulator all call `rollout`, so a plan is
scored with exactly the model it was optimised with (DIPP had three variants; see DESIGN.md).

State s = (x, y, heading, v) in metres, radians and m/s; controls u = (accel m/s^2, steer rad).
The raw controls are bounded smoothly, a = a_max tanh(u_a / a_max), delta = d_max tanh(u_d / d_max),
so gradients never vanish at a hard clamp. With one step dt (semi-implicit Euler, as DIPP):

    v_t     = v_{t-1} + a_t dt
    theta_t = theta_{t-1} + v_t tan(delta_t) / L dt
    x_t     = x_{t-1} + v_t cos(theta_t) dt
    y_t     = y_{t-1} + v_t sin(theta_t) dt

Each recursion is a running sum, computed as a product with a lower-triangular matrix: one GEMM
per channel, which vectorises far better under `jax.jacfwd`/`vmap` than a sequential scan.

**The speed does not go below zero** (much): the integrated speed w_t = v_0 + sum a dt drives a
forward speed v_t = phi(w_t), phi(w) = w for w >= 0 and w / (1 - w / eps) below, which is C^1
(phi'(0) = 1), increasing, and bounded below by -eps (`BicycleParams.reverse_eps`, 0.05 m/s).
Why this model, not the alternatives:
- a hard clamp max(v, 0) (DIPP's) has a zero gradient at every stopped step, so a plan that
  stops can never learn to start again; phi' decays only polynomially, 1 / (1 - w / eps)^2;
- a clamp applied inside the recursion (v_t = max(v_{t-1} + a dt, 0)) would stop at once when
  braking ends, but makes each speed a product of the previous steps' gates: the running-sum
  form (one GEMM per channel) and the closed-form Jacobian below are lost, and with them most
  of the planner's speed;
- a soft plus or sqrt-smoothed max moves the car at phi(0) > 0 when it should stand still.
The price of the running-sum form: braking below zero builds a "hold" (w < 0) that must be
driven back before the car moves again, like holding the brake. The costs see the commanded
acceleration, so a plan gains nothing from it; a stopped EV behind a stopped lead vehicle
(w slightly < 0, v ~ 0) is an ordinary, well-conditioned solution of the damped GN step.
"""
from typing import NamedTuple, Optional, Sequence

import jax.numpy as jnp

from jaxplan.planner.indexing import take_steps


class BicycleParams(NamedTuple):
  """Static constants of the model (hashable, so usable as a jit static argument)."""
  dt: float = 0.1          # s
  wheelbase: float = 3.089  # m
  max_accel: float = 5.0   # m/s^2
  max_steer: float = 0.5   # rad
  reverse_eps: float = 0.05  # m/s: the speed never drops below -reverse_eps (see above)


def bound_controls(controls, params: BicycleParams):
  """Smoothly bounded physical controls. controls [..., T, 2] -> [..., T, 2]."""
  limits = jnp.asarray([params.max_accel, params.max_steer], controls.dtype)
  return limits * jnp.tanh(controls / limits)


def forward_speed(w, eps: float):
  """phi(w): w where w >= 0, w / (1 - w / eps) below (> -eps); and phi'(w). w [...]."""
  neg = jnp.minimum(w, 0.0)
  gate = 1.0 / (1.0 - neg / eps)
  return jnp.maximum(w, 0.0) + neg * gate, gate * gate


def speed_gate(state0, controls, params: BicycleParams = BicycleParams()):
  """phi'(w_t) [T]: d v_t / d w_t of the forward speed (1 while driving, < 1 below zero), the
  factor the speed rows' closed-form Jacobian needs. state0 [4], controls [T, 2] raw."""
  a = bound_controls(controls, params)[:, 0]
  return forward_speed(state0[3] + _running_sum(a * params.dt), params.reverse_eps)[1]


def _running_sum(x):
  """Cumulative sum over the leading (time) axis as a lower-triangular product. x [T, ...]."""
  t = x.shape[0]
  tri = jnp.tril(jnp.ones((t, t), x.dtype))
  return jnp.tensordot(tri, x, axes=1)


def rollout(state0, controls, params: BicycleParams = BicycleParams()):
  """Integrates the bicycle model from one current state.

  Args:
    state0: current state [4] (x, y, heading, v).
    controls: raw controls [T, 2] (accel, steer), bounded inside by `bound_controls`.
    params: model constants.

  Returns:
    states [T, 4] (x, y, heading, v) at steps 1..T (the current state is not included).
    Headings are not wrapped (they are continuous); wrap where an angle is compared.
  """
  phys = bound_controls(controls, params)
  dt = params.dt
  v, _ = forward_speed(state0[3] + _running_sum(phys[:, 0] * dt), params.reverse_eps)
  theta = state0[2] + _running_sum(v * jnp.tan(phys[:, 1]) / params.wheelbase * dt)
  x = state0[0] + _running_sum(v * jnp.cos(theta) * dt)
  y = state0[1] + _running_sum(v * jnp.sin(theta) * dt)
  return jnp.stack([x, y, theta, v], axis=-1)


def wrap_angle(angle):
  """Wraps angles to [-pi, pi)."""
  return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def smooth_wrap_angle(angle):
  """Wraps to (-pi, pi] with atan2: differentiable everywhere (used in residuals)."""
  return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _excl_cumsum(x):
  """[0, x_0, x_0 + x_1, ...] : the running sum up to but excluding each index. [T]"""
  return _running_sum(x) - x


def rollout_jacobian(state0, controls, params: BicycleParams = BicycleParams(),
                     steps: Optional[Sequence[int]] = None):
  """The rollout and its exact Jacobian w.r.t. the raw controls, in closed form.

  Every channel is a running sum, so d(state_t)/d(u_s) is lower triangular in (t, s), and each
  block is an outer difference of running sums (no matrix product). With the speed gate
  p_t = phi'(w_t) (see the module docstring) and kappa = tan(delta) / L dt:
    dv_t/da_s  = [s<=t] dt g_a,s p_t                                 (g = d bound / d u)
    dth_t/da_s = [s<=t] dt g_a,s (K_t - K_{s-1}),   K = cumsum(kappa p)
    dth_t/dd_s = [s<=t] h_s,                        h = v dt sec^2(delta) g_d / L
    dx_t/da_s  = [s<=t] dt g_a,s ((C_t - C_{s-1}) - (Q_t - Q_{s-1}) + K_{s-1} (S_t - S_{s-1}))
    dx_t/dd_s  = -[s<=t] h_s (S_t - S_{s-1})
  with c = dt cos(th) p, q = dt v sin(th) K, S = cumsum(dt v sin(th)), C = cumsum(c),
  Q = cumsum(q); y alike with (sin, -cos).

  Args:
    state0: [4]; controls: [T, 2].
    steps: optional static 0-based steps t (S of them) at which the Jacobian is wanted; the
      planner's state rows read about half of the T steps, and forming the rest cost as much
      as the Cholesky step. Default: every step.

  Returns:
    states [T, 4] and jac [S, 4, T, 2] with jac[i_t, i, s, j] = d states[steps[i_t], i] /
    d controls[s, j] (S = T and steps = 0..T-1 by default).
  """
  t_len = controls.shape[0]
  dt, wb = params.dt, params.wheelbase
  limits = jnp.asarray([params.max_accel, params.max_steer], controls.dtype)
  th_u = jnp.tanh(controls / limits)
  phys = limits * th_u
  gain = 1.0 - th_u * th_u                                          # [T, 2]
  a, delta = phys[:, 0], phys[:, 1]
  v, gate = forward_speed(state0[3] + _running_sum(a * dt), params.reverse_eps)
  tan_d = jnp.tan(delta)
  kappa = tan_d / wb * dt
  theta = state0[2] + _running_sum(v * kappa)
  cos_t, sin_t = jnp.cos(theta), jnp.sin(theta)
  x = state0[0] + _running_sum(v * cos_t * dt)
  y = state0[1] + _running_sum(v * sin_t * dt)
  states = jnp.stack([x, y, theta, v], -1)

  steps = tuple(range(t_len)) if steps is None else tuple(steps)
  rows = lambda x: take_steps(x, steps, 0)                         # the wanted steps t
  lower = rows(jnp.tril(jnp.ones((t_len, t_len), controls.dtype)))
  def outer(f):  # [t, s] -> F_t - F_{s-1} for the running sum F of f
    cum = _running_sum(f)
    return rows(cum)[:, None] - (cum - f)[None, :]
  ga = dt * gain[:, 0]
  kg = kappa * gate
  k_excl = _excl_cumsum(kg)
  h = v * dt * (1.0 + tan_d * tan_d) * gain[:, 1] / wb
  vs, vc = dt * v * sin_t, dt * v * cos_t
  s_out, c_out = outer(vs), outer(vc)
  jv_a = lower * ga[None, :] * rows(gate)[:, None]
  jth_a = lower * ga[None, :] * outer(kg)
  jth_d = lower * h[None, :]
  k = _running_sum(kg)
  jx_a = lower * ga[None, :] * (outer(dt * cos_t * gate) - outer(vs * k)
                                + k_excl[None, :] * s_out)
  jy_a = lower * ga[None, :] * (outer(dt * sin_t * gate) + outer(vc * k)
                                - k_excl[None, :] * c_out)
  jx_d = -lower * h[None, :] * s_out
  jy_d = lower * h[None, :] * c_out
  zeros = jnp.zeros_like(jv_a)
  jac = jnp.stack([jnp.stack([jx_a, jx_d], -1), jnp.stack([jy_a, jy_d], -1),
                   jnp.stack([jth_a, jth_d], -1), jnp.stack([jv_a, zeros], -1)], 1)
  return states, jac
