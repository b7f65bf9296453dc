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
import math

import jax
import jax.numpy as jnp

from jaxplan.geometry import circle_centers


def top_k_mean(values, k, valid=None):
  """Mean of the k largest valid entries along the last axis.

  Args:
    values: [..., M].
    k: int or integer array broadcastable to [...]; clipped to the number of valid entries.
    valid: optional bool [..., M]; invalid entries never count.

  Returns:
    [...]; 0 where no entry is valid.
  """
  if valid is None:
    valid = jnp.ones(values.shape, bool)
  x = jnp.where(valid, values, -jnp.inf)
  order = jnp.argsort(-jax.lax.stop_gradient(x), axis=-1)
  xs = jnp.take_along_axis(jnp.where(valid, values, 0.0), order, -1)
  rank = jnp.arange(values.shape[-1])
  kk = jnp.minimum(jnp.asarray(k)[..., None], jnp.sum(valid, -1, keepdims=True))
  w = (rank < kk).astype(values.dtype)
  return jnp.sum(w * xs, -1) / jnp.maximum(jnp.sum(w, -1), 1.0)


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
  agent_xy = jnp.moveaxis(ctx.agents[:, :, jnp.asarray(key_idx), :2], 2, 0)  # [K, M, N, 2]
  diff = ev_xy[:, None, None, :] - agent_xy
  dist = jnp.sqrt(jnp.sum(diff * diff, -1) + 1e-9)                 # [K, M, N]
  inter = jnp.moveaxis(interacting, 2, 0)                          # [K, M, N]
  masked = jnp.where(inter, jax.lax.stop_gradient(dist), jnp.inf)
  nearest = jnp.argmin(masked, axis=-1)                            # [K, M]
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
      gradient, so it asks to brake, not to swerve). Without it a plan that starts still behind a stopped
      lead sees no gap at its first linearisation (the circles are > margin apart), steps
      toward the speed limit and ends up through the lead, where the circles push it on.

  Returns:
    gaps [K, M] >= 0; 0 for padded samples and where no valid agent ahead is within reach.
  """
  poses = ctx.agents[:, :, jnp.asarray(step_idx)]                            # [M, N, K, 3]
  ce, ue = circle_centers(ev_pose[:, :3], ctx.ev_size)                      # [K, 5, 2], [5]
  ca, ua = circle_centers(poses, ctx.agents_size)                           # [M,N,K,5,2], [N,5]
  # The closest pair is picked without gradient over all 5 x 5 pairs; only its distance is
  # differentiated (the same value and, away from ties, the same gradient as a min over all
  # pairs, with 1/25 of the tangent work: this runs under 4 forward-mode passes per iteration).
  sg = jax.lax.stop_gradient
  diff = sg(ce)[None, None, :, :, None] - sg(ca)[:, :, :, None]              # [M,N,K,5,5,2]
  pair = (ue[:, None] & ua[:, None, :])[None, :, None]                      # [1, N, 1, 5, 5]
  d2 = jnp.where(pair, jnp.sum(diff * diff, -1), jnp.inf)
  best = jnp.argmin(d2.reshape(d2.shape[:3] + (25,)), -1)                   # [M, N, K]
  pick_ev = jax.nn.one_hot(best // 5, 5, dtype=ce.dtype)                     # [M, N, K, 5]
  pick_sa = jax.nn.one_hot(best % 5, 5, dtype=ca.dtype)
  gap_xy = (jnp.einsum('mnkc,kcd->mnkd', pick_ev, ce)
            - jnp.einsum('mnkc,mnkcd->mnkd', pick_sa, ca))
  d_min = jnp.moveaxis(jnp.sqrt(jnp.sum(gap_xy * gap_xy, -1) + 1e-9), 2, 0)     # [K, M, N]
  reach = (ctx.ev_size[1] + ctx.agents_size[:, 1]) / jnp.sqrt(3.8) + margin  # [N]
  agents = jnp.moveaxis(poses, 2, 0)                                         # [K, M, N, 3]
  heading = sg(ev_pose[:, None, None, 2])
  rel = sg(agents[..., :2] - ev_pose[:, None, None, :2])
  along = rel[..., 0] * jnp.cos(heading) + rel[..., 1] * jnp.sin(heading)   # [K, M, N]
  counted = (ctx.agents_valid[None, None] & ctx.sample_valid[None, :, None]
             & (along > -0.5 * ctx.ev_size[0]))
  gap = jax.nn.relu(reach - jnp.where(counted, d_min, 0.0))
  if follow_margin is not None:
    lateral = rel[..., 1] * jnp.cos(heading) - rel[..., 0] * jnp.sin(heading)
    in_path = counted & (along > 0) & (jnp.abs(lateral) < 0.5 * (
        ctx.ev_size[1] + ctx.agents_size[:, 1]) + lateral_margin)
    # longitudinal distance, differentiated through the EV's and the agent's positions only:
    # the following gap asks to brake, not to swerve (the circles handle the sides)
    centre = agents[..., :2] - ev_pose[:, None, None, :2]
    ahead = centre[..., 0] * jnp.cos(heading) + centre[..., 1] * jnp.sin(heading)   # [K, M, N]
    eps = 0.5 * (ctx.ev_size[0] + ctx.agents_size[:, 0]) + follow_margin
    gap = jnp.maximum(gap, jnp.where(in_path, jax.nn.relu(eps - ahead), 0.0))
  return jnp.max(jnp.where(counted, gap, 0.0), -1)
