"""Empirical CVaR over sampled futures: the safety residual of the paper.

Per sample m and time t a gap d_gap >= 0 (how far the plan intrudes on the agent it may hit);
over the M samples, the k = ceil(M delta) largest gaps at each t are kept: the residual row of
time t is their mean (1/k) sum_{i<=k} d_gap^(i),t, and the cost is 1/2 sum_t w^2 row_t^2.
Two gap models (`PlannerConfig.safety`):

- 'frenet' (the paper's, DIPP's): at 10 key times, the *interacting agent* is the closest valid
  agent ahead of the EV in its corridor (|l_ev - l_sa| < (W_ev + W_sa) / 2 + lateral margin in
  the route's Frenet frame); d_gap = max(eps - d, 0), eps = (L_ev + L_sa) / 2 + safety margin,
  d the centre distance. Made for car following: an agent crossing, turning or oncoming a few
  metres beside the route is never in the corridor, so the plan drives into it at junctions.
- 'circles' (ours): every `safety_stride`-th step, every valid agent not behind the EV, by
  DIPP's circle decomposition of both vehicles (the metric's own collision test):
  d_gap = max over agents of max(r_ev + r_sa + margin - d_min, 0), d_min the closest pair of
  circle centres and r = W / sqrt(3.8). It sees whatever the plan's positions come near, in
  any direction, with a gradient that pushes the plan's nearest circle away from the agent's.
  Agents behind the EV (centre behind its rear axle line) are left out: against a follower the
  only remedy is to speed up, which the collision metric's "unavoidable" class covers. An agent
  ahead in the EV's own path also gets the frenet term's following distance (the gap is the
  larger of the two), so a plan that starts still behind a stopped lead sees it at once.
"""
import jax
import jax.numpy as jnp

from jaxplan.geometry import circle_centers
from jaxplan.planner.indexing import argmin_first, take_steps


def top_k_mean(values, k, valid=None):
  """Mean of the k largest valid entries along the last axis.

  The selection is a mask, not a sort: entry i is kept when fewer than k valid entries rank
  above it (larger, or equal with a lower index), so the mean is a weighted sum whose
  forward-mode tangent is a product with that mask. (A sort and a gather of the sorted values
  were the planner's most expensive tangent on CPU: XLA recomputed the gathered gaps per row.)
  O(M^2) comparisons per row, M = the number of samples.

  Args:
    values: [..., M].
    k: int or integer array broadcastable to [...]; clipped to the number of valid entries.
    valid: optional bool [..., M]; invalid entries never count.

  Returns:
    [...]; 0 where no entry is valid.
  """
  if valid is None:
    valid = jnp.ones(values.shape, bool)
  x = jax.lax.stop_gradient(values)
  m = values.shape[-1]
  lower = jnp.arange(m)[:, None] < jnp.arange(m)[None, :]            # [j, i]: j before i
  xj, xi = x[..., :, None], x[..., None, :]                          # [..., j, i]
  above = valid[..., :, None] & ((xj > xi) | ((xj == xi) & lower))
  rank = jnp.sum(above, -2)                                          # [..., M]
  kk = jnp.minimum(jnp.asarray(k)[..., None], jnp.sum(valid, -1, keepdims=True))
  w = (valid & (rank < kk)).astype(values.dtype)
  return jnp.sum(w * jnp.where(valid, values, 0.0), -1) / jnp.maximum(jnp.sum(w, -1), 1.0)


def cvar_k(num_valid, delta):
  """k = ceil(M_valid * delta), at least 1 (integer array)."""
  return jnp.maximum(1, jnp.ceil(num_valid * delta - 1e-6).astype(jnp.int32))


def top_k_residuals(gaps, delta, sample_valid):
  """CVaR residual rows from gaps [K, M]: one row per key time, the mean of its k largest gaps.

  Row t is (1/k) sum_{i<=k} gap^(i),t with k = ceil(M_valid * delta) (dynamic, from the valid
  samples), so the cost 1/2 sum_t row_t^2 is the squared CVaR of each key time: M identical
  samples give the same safety cost for any M and delta (rows of gap / k would instead weaken
  the term k-fold as k grows). Padded samples never count. Returns [K].
  """
  k = cvar_k(jnp.sum(sample_valid), delta)
  return top_k_mean(gaps, k, jnp.broadcast_to(sample_valid[None, :], gaps.shape))


def safety_gaps(ev_xy, ev_s, ev_l, ctx, key_idx, lateral_margin, safety_margin):
  """Gap to the interacting agent per sample and key time.

  Args:
    ev_xy: [K, 2] planned EV positions at the key times.
    ev_s, ev_l: [K] their Frenet coordinates (used without gradient to pick the agent).
    ctx: PlanContext (agents [M, N, T, 3], agents_s/agents_l [M, N, K], sizes, masks).
    key_idx: K static 0-based step indices.
    lateral_margin: m added to the half widths for the corridor test.
    safety_margin: m added to the half lengths for eps.

  Returns:
    gaps [K, M] >= 0; 0 where a sample has no interacting agent or is padded.
  """
  s_a, l_a = ctx.agents_s, ctx.agents_l                            # [M, N, K]
  ev_s = jax.lax.stop_gradient(ev_s)
  ev_l = jax.lax.stop_gradient(ev_l)
  width = ctx.ev_size[1] + ctx.agents_size[:, 1]                  # [N]
  corridor = 0.5 * width[None, :, None] + lateral_margin
  interacting = (ctx.agents_valid[None, :, None] & ctx.sample_valid[:, None, None]
                 & (s_a - ev_s > 0) & (jnp.abs(ev_l - l_a) < corridor))   # [M, N, K]
  agent_xy = jnp.moveaxis(take_steps(ctx.agents[..., :2], key_idx, 2), 2, 0)  # [K, M, N, 2]
  diff = ev_xy[:, None, None, :] - agent_xy
  dist = jnp.sqrt(jnp.sum(diff * diff, -1) + 1e-9)                 # [K, M, N]
  inter = jnp.moveaxis(interacting, 2, 0)                          # [K, M, N]
  masked = jnp.where(inter, jax.lax.stop_gradient(dist), jnp.inf)
  nearest = argmin_first(masked)                                   # [K, M]
  d = jnp.take_along_axis(dist, nearest[..., None], -1)[..., 0]
  length = ctx.agents_size[nearest, 0]                             # [K, M]
  eps = 0.5 * (ctx.ev_size[0] + length) + safety_margin
  any_inter = jnp.any(inter, -1)
  return jnp.where(any_inter, jax.nn.relu(eps - d), 0.0)


def circle_gaps(ev_pose, ctx, step_idx, margin, follow_margin=None, lateral_margin=0.5):
  """Circle-decomposition gap to the most intruded-on agent, per sample and step.

  Args:
    ev_pose: [K, >=3] planned EV (x, y, heading) at the steps `step_idx` (K static indices).
    ctx: PlanContext (agents [M, N, T, 3], ev_size, agents_size [N, 2], masks).
    margin: m of clearance wanted beyond the circles' contact.
    follow_margin: optional m: for an agent ahead in the EV's path (centre ahead of the EV's
      centre, |lateral offset| < (W_ev + W_sa) / 2 + lateral_margin, in the planned EV's own
      frame) the gap is at least (L_ev + L_sa) / 2 + follow_margin - its distance along the
      EV's heading (the frenet term's following distance; heading held constant in the
      gradient, so it asks to brake, not to swerve). Without it a plan that starts still
      behind a stopped lead sees no gap at its first linearisation (the circles are > margin
      apart), steps toward the speed limit and ends up through the lead, where the circles
      push it on.

  Returns:
    gaps [K, M] >= 0; 0 for padded samples and where no valid agent ahead is within reach.
  """
  sg = jax.lax.stop_gradient
  poses = take_steps(ctx.agents, step_idx, 2)                                # [M, N, K, 3]
  ca, ua = circle_centers(poses, ctx.agents_size)                           # [M,N,K,5,2], [N,5]
  ev_xy, ev_h = ev_pose[:, :2], ev_pose[:, 2]                              # [K, 2], [K]
  ev_dir = jnp.stack([jnp.cos(ev_h), jnp.sin(ev_h)], -1)                   # [K, 2]
  # The closest pair of circles is picked without gradient; only its distance is differentiated
  # (the value and, away from ties, the gradient of a min over all pairs). The EV's circles are
  # evenly spaced on its axis (2, 3 or 5 of them from -(L - W) / 2 to (L - W) / 2), so the one
  # nearest to an agent's circle is the one nearest along the axis: 5 candidate pairs per
  # agent and step, not 25.
  length, width = ctx.ev_size[0], ctx.ev_size[1]
  half = 0.5 * jnp.abs(length - width)    # the set of offsets is symmetric: |L - W| alike
  count = jnp.where(length >= 8, 5, jnp.where(length >= 4, 3, 2))
  spacing = jnp.maximum(2.0 * half / (count - 1), 1e-6)
  rel_c = sg(ca - ev_xy[None, None, :, None])                               # [M, N, K, 5, 2]
  along_c = jnp.sum(rel_c * sg(ev_dir)[None, None, :, None], -1)           # [M, N, K, 5]
  lat_c2 = jnp.sum(rel_c * rel_c, -1) - along_c * along_c
  slot = jnp.clip(jnp.round((along_c + half) / spacing), 0, count - 1)
  off = slot * spacing - half                                               # nearest EV circle
  d2 = jnp.where(ua[None, :, None], (along_c - off) ** 2 + lat_c2, jnp.inf)
  best = argmin_first(d2)                                                   # [M, N, K]
  pick = jax.nn.one_hot(best, 5, dtype=ca.dtype)                            # agent circle
  off_ev = sg(jnp.sum(pick * off, -1))                                      # [M, N, K]
  ca_sel = jnp.sum(pick[..., None] * ca, -2)                                # [M, N, K, 2]
  # products and sums throughout: with [M, N, K] batch dimensions a dot or a gather of
  # 5-vectors is slow on CPU, and XLA fuses these into the 4 forward-mode passes
  gap_xy = ev_xy[None, None] + off_ev[..., None] * ev_dir[None, None] - ca_sel
  d_min = jnp.sqrt(jnp.sum(gap_xy * gap_xy, -1) + 1e-9)                    # [M, N, K]
  reach = ((width + ctx.agents_size[:, 1]) / jnp.sqrt(3.8) + margin)[None, :, None]
  heading_dir = sg(ev_dir)[None, None]                                      # [1, 1, K, 2]
  rel = sg(poses[..., :2] - ev_xy[None, None])                             # [M, N, K, 2]
  along = jnp.sum(rel * heading_dir, -1)                                    # [M, N, K]
  counted = (ctx.agents_valid[None, :, None] & ctx.sample_valid[:, None, None]
             & (along > -0.5 * length))
  gap = jax.nn.relu(reach - jnp.where(counted, d_min, 0.0))
  if follow_margin is not None:
    lateral = rel[..., 1] * heading_dir[..., 0] - rel[..., 0] * heading_dir[..., 1]
    in_path = counted & (along > 0) & (jnp.abs(lateral) < (0.5 * (
        width + ctx.agents_size[:, 1]) + lateral_margin)[None, :, None])
    # longitudinal distance, differentiated through the EV's and the agent's positions only:
    # the following gap asks to brake, not to swerve (the circles handle the sides)
    ahead = jnp.sum((poses[..., :2] - ev_xy[None, None]) * heading_dir, -1)   # [M, N, K]
    eps = (0.5 * (length + ctx.agents_size[:, 0]) + follow_margin)[None, :, None]
    gap = jnp.maximum(gap, jnp.where(in_path, jax.nn.relu(eps - ahead), 0.0))
  return jnp.max(jnp.where(counted, gap, 0.0), 1).T                         # [K, M]
