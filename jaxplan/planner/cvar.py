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

from jaxplan.geometry import circle_offsets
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
  ev_xy, ev_dir = ev_pose[:, :2], jnp.stack([jnp.cos(ev_pose[:, 2]), jnp.sin(ev_pose[:, 2])], -1)
  e_xy, e_dir = sg(ev_xy), sg(ev_dir)                                       # [K, 2]
  length, width = ctx.ev_size[0], ctx.ev_size[1]
  half, spacing = _ev_circles(ctx.ev_size)
  # 1. Without gradient, every sample, agent and step: the closest pair and its gap
  # (`_pair_search`), and the agent with the largest gap, by one integer max reduction over the
  # agents of a key: the gap's float bits with, in the lowest mantissa bits, the agent's index
  # (reversed: the first agent wins ties), its circle, the EV's circle and whether the
  # following distance gave the gap. Non-negative floats order like their bits, so gaps within
  # 2^-(mantissa bits - code bits) relative of each other tie (float32, 10 agents: 2.4e-4); the
  # chosen pair's gap is then recomputed exactly. One reduction with one output, so XLA:CPU
  # runs the search once: separate max / argmax / selections were each fused with the whole
  # search and recomputed it, and a variadic (value, index) reduction is not vectorised
  # (bench/results/planner_compare.md: the planner 1.2-1.3x faster to test, 2.6x to train).
  n = poses.shape[1]
  base = ctx.agents_valid[None, :, None] & ctx.sample_valid[:, None, None]   # [M, N, 1]
  gap, j, slot, use_follow = _pair_search(
      e_xy[None, None], e_dir[None, None], sg(poses), ctx.agents_size[None, :, None], base,
      ctx.ev_size, margin, follow_margin, lateral_margin)                  # each [M, N, K]
  n_bits = max(1, (n - 1).bit_length())
  mantissa = jnp.finfo(gap.dtype).nmant
  if n_bits + 7 > mantissa - 8:
    raise ValueError(f'circle_gaps: {n} agents leave too few mantissa bits of {gap.dtype} '
                     'to rank their gaps')
  as_int = {4: jnp.int32, 8: jnp.int64}[gap.dtype.itemsize]
  code = (((n - 1 - jnp.arange(n, dtype=as_int))[None, :, None] << 7)
          | (j.astype(as_int) << 4) | (slot.astype(as_int) << 1) | use_follow.astype(as_int))
  low = (1 << (n_bits + 7)) - 1
  key = (jax.lax.bitcast_convert_type(gap, as_int) & ~low) | code
  key = jnp.max(key, 1)                                                     # [M, K]
  best_n = (n - 1 - ((key & low) >> 7)).astype(jnp.int32)
  # 2. The chosen pair only ([M, K]), with gradient: the forward-mode passes of the solver and
  # the backward pass of training never touch the search.
  pick = jax.nn.one_hot(best_n, n, axis=1, dtype=gap.dtype)                # [M, N, K]
  select = lambda x: jnp.sum(pick[..., None] * x, 1)
  a_pose = select(poses)                                                    # [M, K, 3]
  a_size = select(jnp.broadcast_to(ctx.agents_size[None, :, None], pick.shape + (2,)))
  offsets = circle_offsets(a_size)[0]                                       # [M, K, 5]
  o_agent = jnp.sum(jax.nn.one_hot((key >> 4) & 7, 5, dtype=gap.dtype) * offsets, -1)
  o_ev = ((key >> 1) & 7).astype(gap.dtype) * spacing - half
  a_dir = jnp.stack([jnp.cos(a_pose[..., 2]), jnp.sin(a_pose[..., 2])], -1)
  gap_xy = (ev_xy[None] + o_ev[..., None] * ev_dir[None]
            - a_pose[..., :2] - o_agent[..., None] * a_dir)
  d_min = jnp.sqrt(jnp.sum(gap_xy * gap_xy, -1) + 1e-9)                    # [M, K]
  out = jax.nn.relu((width + a_size[..., 1]) / jnp.sqrt(3.8) + margin - d_min)
  if follow_margin is not None:
    # longitudinal distance, differentiated through the EV's and the agent's positions only:
    # the following gap asks to brake, not to swerve (the circles handle the sides)
    ahead = jnp.sum((a_pose[..., :2] - ev_xy[None]) * e_dir[None], -1)
    out = jnp.where((key & 1) > 0, jax.nn.relu(
        0.5 * (length + a_size[..., 0]) + follow_margin - ahead), out)
  return jnp.where(key > low, out, 0.0).T                                   # [K, M]


def _ev_circles(ev_size):
  """The EV's circle centres along its axis: -half, -half + spacing, ..., half (2, 3 or 5)."""
  length, width = ev_size[0], ev_size[1]
  half = 0.5 * jnp.abs(length - width)    # the set of offsets is symmetric: |L - W| alike
  count = jnp.where(length >= 8, 5, jnp.where(length >= 4, 3, 2))
  return half, jnp.maximum(2.0 * half / (count - 1), 1e-6)


def _pair_search(e_xy, e_dir, a_pose, a_size, base, ev_size, margin, follow_margin,
                 lateral_margin):
  """The closest pair of circles between the EV and an agent, and the gap (no gradient).

  In the EV's frame: the EV's circles are evenly spaced on its axis (`_ev_circles`), so the one
  nearest to an agent's circle is the one nearest along the axis: 5 candidate pairs, not 25,
  a loop over the 5 agent circles on whole arrays (a trailing axis of 5 made strided
  reductions on CPU).

  Args (broadcasting to one shape S): e_xy, e_dir [S, 2] EV position and heading vector;
    a_pose [S, 3] agent pose; a_size [S, 2]; base [S] bool: valid agent in a valid sample.

  Returns gap [S] (0 where not counted: base False or the agent's centre behind the EV's by
  more than L / 2), the pair: the agent's circle j (`circle_offsets` order) and the EV's
  circle slot (0 = rearmost) [S] int32, and use_follow [S] bool (the following distance, not
  the circles, gave the gap).
  """
  length, width = ev_size[0], ev_size[1]
  half, spacing = _ev_circles(ev_size)
  count = jnp.round(2.0 * half / spacing) + 1
  rel = a_pose[..., :2] - e_xy
  along = rel[..., 0] * e_dir[..., 0] + rel[..., 1] * e_dir[..., 1]
  lateral = rel[..., 1] * e_dir[..., 0] - rel[..., 0] * e_dir[..., 1]
  a_cos, a_sin = jnp.cos(a_pose[..., 2]), jnp.sin(a_pose[..., 2])
  cos_rel = a_cos * e_dir[..., 0] + a_sin * e_dir[..., 1]                # agent axis, EV frame
  sin_rel = a_sin * e_dir[..., 0] - a_cos * e_dir[..., 1]
  offsets, used = circle_offsets(a_size)                                    # [S, 5]
  d2 = jnp.full(along.shape, jnp.inf, along.dtype)
  best_j, best_slot = jnp.zeros(along.shape, jnp.int32), jnp.zeros(along.shape, jnp.int32)
  for j in range(offsets.shape[-1]):
    along_j = along + offsets[..., j] * cos_rel
    lat_j = lateral + offsets[..., j] * sin_rel
    slot = jnp.clip(jnp.round((along_j + half) / spacing), 0, count - 1)
    d2_j = jnp.where(used[..., j], (along_j - (slot * spacing - half)) ** 2 + lat_j ** 2, jnp.inf)
    closer = d2_j < d2                    # strict: the first closest pair wins ties
    d2 = jnp.where(closer, d2_j, d2)
    best_j = jnp.where(closer, j, best_j)
    best_slot = jnp.where(closer, slot.astype(jnp.int32), best_slot)
  counted = base & (along > -0.5 * length)
  reach = (width + a_size[..., 1]) / jnp.sqrt(3.8) + margin
  gap = jnp.where(counted, jax.nn.relu(reach - jnp.sqrt(d2 + 1e-9)), 0.0)
  use_follow = jnp.zeros(gap.shape, bool)
  if follow_margin is not None:
    in_path = counted & (along > 0) & (jnp.abs(lateral) < 0.5 * (width + a_size[..., 1])
                                       + lateral_margin)
    follow = jnp.where(in_path, jax.nn.relu(0.5 * (length + a_size[..., 0]) + follow_margin
                                            - along), 0.0)
    use_follow = follow > gap
    gap = jnp.maximum(gap, follow)
  return gap, best_j, best_slot, use_follow
