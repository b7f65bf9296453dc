"""Constant turn rate and velocity (CTRV) extrapolation of every agent from its last two history
steps: the no-prediction baseline of the tables (jaxplan.eval.baselines) and, with
`predictor.anchor = 'ctrv'`, the anchor the diffusion predictor's samples are residuals to."""
import jax.numpy as jnp

from jaxplan.planner.dynamics import wrap_angle


def ctrv(batch, horizon: int, dt: float = 0.1):
  """CTRV futures of all agents: [B, A, T, 5] states (x, y, heading, vx, vy), EV frame.

  Speed and yaw rate from the current state and the step before it (yaw rate 0 where that step
  is invalid); the motion direction is the velocity's (the heading's below 0.1 m/s); positions
  are integrated with the midpoint heading of every step. Padded agents (all-zero states) stay
  at rest where they are.
  """
  cur, prev = batch.agents[:, :, -1], batch.agents[:, :, -2]
  ok = batch.agents_valid[:, :, -1] & batch.agents_valid[:, :, -2]
  speed = jnp.hypot(cur[..., 3], cur[..., 4])
  yaw = jnp.where(ok, wrap_angle(cur[..., 2] - prev[..., 2]) / dt, 0.0)
  vel_dir = jnp.arctan2(cur[..., 4], cur[..., 3])
  direction = jnp.where(speed > 0.1, vel_dir, cur[..., 2])
  k = jnp.arange(1, horizon + 1) * dt                                  # [T]
  th = direction[..., None] + yaw[..., None] * k                       # [B, A, T]
  mid = th - 0.5 * yaw[..., None] * dt
  x = cur[..., None, 0] + jnp.cumsum(speed[..., None] * jnp.cos(mid) * dt, -1)
  y = cur[..., None, 1] + jnp.cumsum(speed[..., None] * jnp.sin(mid) * dt, -1)
  head = cur[..., None, 2] + yaw[..., None] * k
  return jnp.stack([x, y, head, speed[..., None] * jnp.cos(th), speed[..., None] * jnp.sin(th)],
                   -1)
