"""Evaluation metrics: pure jnp, batched over [B], masks respected. One implementation, used by
validation during training, open-loop and closed-loop evaluation.

Definitions follow DIPP's evaluation code (../shared/reference/dipp-gameformer.md, section 1.6)
unless stated; where DIPP has a bug we say so and do what it meant.
"""
import jax.numpy as jnp

from jaxplan.geometry import box_corners, boxes_overlap, circle_centers  # noqa: F401

L2_STEPS = {'1s': 9, '3s': 29, '5s': 49}   # 0-based future indices (DIPP: error[9], [29], [49])


def displacement(pred_xy, gt_xy):
  """||pred - gt|| per step: [..., T, 2] x2 -> [..., T]."""
  return jnp.linalg.norm(pred_xy - gt_xy, axis=-1)


def planning_l2(plan_xy, gt_xy, valid, steps=L2_STEPS):
  """Planned EV vs logged EV at fixed horizons.

  Args: plan_xy, gt_xy [B, T, 2]; valid [B, T].
  Returns: dict name -> ([B] L2, [B] valid) for each horizon, plus 'mean' (ADE over valid steps).
  """
  err = displacement(plan_xy, gt_xy)
  out = {k: (err[:, i], valid[:, i]) for k, i in steps.items()}
  v = valid.astype(err.dtype)
  out['mean'] = ((err * v).sum(-1) / jnp.maximum(v.sum(-1), 1.0), valid.any(-1))
  return out


def min_ade_fde(samples_xy, gt_xy, valid):
  """Joint minADE / minFDE over M sampled futures of the surrounding agents.

  For sample m, ADE_m is the mean displacement over every valid (agent, step) of the scene and
  FDE_m the mean final-step displacement over agents whose final step is valid; minADE = min_m
  ADE_m and minFDE = min_m FDE_m (each minimised on its own, as the paper reports them). A joint
  metric: all agents of a scene must be right in the same sample.

  Args:
    samples_xy: [B, M, N, T, 2]; gt_xy: [B, N, T, 2]; valid: [B, N, T].
  Returns:
    (min_ade [B], min_fde [B], scene_valid [B]).
  """
  err = displacement(samples_xy, gt_xy[:, None])                      # [B, M, N, T]
  v = valid[:, None].astype(err.dtype)
  ade = (err * v).sum((-1, -2)) / jnp.maximum(v.sum((-1, -2)), 1.0)    # [B, M]
  vf = v[..., -1]
  fde = (err[..., -1] * vf).sum(-1) / jnp.maximum(vf.sum(-1), 1.0)
  return ade.min(1), fde.min(1), valid.any((-1, -2))


def _boxes(traj, size):
  """traj [..., T, >=3], size [..., 2] -> corners [..., T, 4, 2]."""
  return box_corners(traj[..., 0], traj[..., 1], traj[..., 2], size[..., None, 0],
                     size[..., None, 1], xp=jnp)


def _box_hits(plan, ev_size, agents, agents_size):
  """[B, N, T] oriented-box overlap of the planned EV with every agent at every step."""
  return boxes_overlap(_boxes(plan, ev_size)[:, None], _boxes(agents, agents_size), xp=jnp)


def collision_ahead(plan, ev_size, agents, agents_size, valid):
  """Collisions with an agent whose centre is ahead of the EV's centre (along the EV heading)
  at the colliding step: the EV drove into it. The rest (an agent from behind) are, against
  logged non-reactive agents, mostly a logged follower running into an EV that is slower than
  its log, which no planner can avoid by being careful. Same arguments as `collision`, box test.
  Returns [B] bool."""
  hit = _box_hits(plan, ev_size, agents, agents_size) & valid        # [B, N, T]
  d = agents[..., :2] - plan[:, None, :, :2]
  ahead = (d[..., 0] * jnp.cos(plan[:, None, :, 2]) + d[..., 1] * jnp.sin(plan[:, None, :, 2])) > 0
  return jnp.any(hit & ahead, (1, 2))


def braking_plan(ev_state, num_steps: int, dt: float, max_decel: float):
  """The EV braking at max_decel from its current state along its heading until it stops.

  ev_state: [B, 4] (x, y, heading, v). Returns [B, T, 3] (x, y, heading) at steps 1..T."""
  t = dt * jnp.arange(1, num_steps + 1)
  v0 = jnp.maximum(ev_state[:, 3:4], 0.0)
  tt = jnp.minimum(t[None], v0 / max_decel)                             # [B, T]
  s = v0 * tt - 0.5 * max_decel * tt * tt
  h = ev_state[:, 2:3]
  return jnp.stack([ev_state[:, 0:1] + s * jnp.cos(h), ev_state[:, 1:2] + s * jnp.sin(h),
                    jnp.broadcast_to(h, s.shape)], -1)


def drove_into_avoidable(plan, ev_state, ev_size, agents, agents_size, valid, dt: float,
                         max_decel: float):
  """Drove-into collisions (`collision_ahead`) that braking could have avoided: those where
  braking at max_decel from the first step does not drive into an agent. The rest were lost
  before the plan began (an agent ahead already closer than the braking distance, or cutting
  in too close). Rear collisions are never counted (not ahead). Shapes as in `collision`,
  ev_state [B, 4]. Returns [B] bool."""
  into = collision_ahead(plan, ev_size, agents, agents_size, valid)
  brake = braking_plan(ev_state, plan.shape[1], dt, max_decel)
  return into & ~collision_ahead(brake, ev_size, agents, agents_size, valid)


def collision(plan, ev_size, agents, agents_size, valid, method: str = 'box'):
  """Collision of the planned EV with the logged agents at every future step.

  Args:
    plan: [B, T, >=3] planned EV (x, y, heading). ev_size: [B, 2] (length, width).
    agents: [B, N, T, >=3] logged futures. agents_size: [B, N, 2]. valid: [B, N, T].
    method: 'box' (oriented boxes, separating axes; touching counts) or 'circle' (DIPP: circle
      centres closer than (W_ev + W_agent) / sqrt(3.8)).
  Returns:
    (collided [B] bool, first_step [B] int: the first colliding step, T if none).
  """
  if method == 'box':
    hit = _box_hits(plan, ev_size, agents, agents_size)
  elif method == 'circle':
    ce, ue = circle_centers(plan, ev_size)                             # [B, T, 5, 2], [B, 5]
    ca, ua = circle_centers(agents, agents_size)                       # [B, N, T, 5, 2]
    d = jnp.linalg.norm(ce[:, None, :, :, None] - ca[:, :, :, None], axis=-1)  # [B,N,T,5,5]
    thr = (ev_size[:, None, 1] + agents_size[..., 1]) / jnp.sqrt(3.8)  # [B, N]
    pair = ue[:, None, None, :, None] & ua[:, :, None, None, :]
    hit = jnp.any((d < thr[..., None, None, None]) & pair, (-1, -2))
  else:
    raise ValueError(f"collision method must be 'box' or 'circle', got {method!r}")
  hit = jnp.any(hit & valid, 1)                                        # [B, T]
  t = hit.shape[-1]
  first = jnp.where(hit.any(-1), jnp.argmax(hit, -1), t)
  return hit.any(-1), first


def route_distance(points, route):
  """Distance from points [B, T, 2] to the route polyline [B, R, >=2] (segments, not vertices)."""
  a, b = route[:, None, :-1, :2], route[:, None, 1:, :2]               # [B, 1, R-1, 2]
  p = points[:, :, None]
  ab = b - a
  t = jnp.clip(((p - a) * ab).sum(-1) / jnp.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
  return jnp.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(-1)   # [B, T]


def off_route(plan_xy, route, valid=None, threshold: float = 5.0):
  """Any (valid) planned point more than `threshold` m from the route: [B] bool (DIPP: 5 m)."""
  far = route_distance(plan_xy, route) > threshold
  if valid is not None:
    far = far & valid
  return far.any(-1)


def dynamics(traj, valid, dt: float = 0.1):
  """Mean absolute dynamics of a trajectory, DIPP's definitions plus the curvature one.

  From positions only (as DIPP's `check_dynamics`): v = diff(xy) / dt; theta = heading at the
  later step; lon / lat = v in the body frame; acc = diff(lon) / dt; jerk = diff(lon, 2) / dt^2;
  lat_acc = diff(lat) / dt (DIPP: the derivative of the body-frame lateral velocity, which is
  ~0 on a circle at constant speed); lat_acc_curv = |v| * yaw rate = v^2 * curvature.

  Args: traj [B, T, >=3] (x, y, heading); valid [B, T].
  Returns: dict name -> ([B] mean |.| over windows whose steps are all valid, [B] valid).
  """
  xy, th = traj[..., :2], traj[..., 2]
  vel = jnp.diff(xy, axis=1) / dt                                      # [B, T-1, 2]
  c, s = jnp.cos(th[:, 1:]), jnp.sin(th[:, 1:])
  lon = vel[..., 0] * c + vel[..., 1] * s
  lat = vel[..., 1] * c - vel[..., 0] * s
  v2 = valid[:, 1:] & valid[:, :-1]                                    # [B, T-1]
  v3 = v2[:, 1:] & v2[:, :-1]
  v4 = v3[:, 1:] & v3[:, :-1]
  speed = jnp.linalg.norm(vel, axis=-1)
  yaw = jnp.diff(jnp.unwrap(th, axis=1), axis=1) / dt
  vals = {'acc': (jnp.diff(lon, axis=1) / dt, v3),
          'jerk': (jnp.diff(lon, n=2, axis=1) / dt ** 2, v4),
          'lat_acc': (jnp.diff(lat, axis=1) / dt, v3),
          'lat_acc_curv': (speed * yaw, v2)}
  out = {}
  for k, (x, ok) in vals.items():
    w = ok.astype(x.dtype)
    out[k] = ((jnp.abs(jnp.where(ok, x, 0.0)) * w).sum(-1) / jnp.maximum(w.sum(-1), 1.0),
              ok.any(-1))
  return out


REVERSING_SPEED = -0.1   # m/s: a trajectory slower than this somewhere reverses


def min_speed(traj, valid, dt: float = 0.1):
  """The lowest forward speed of a trajectory, from positions only (so every method is judged
  alike, as `dynamics`): the body-frame longitudinal velocity diff(xy) / dt . (cos, sin) of the
  heading at the later step, negative where the trajectory moves backwards.

  Args: traj [B, T, >=3] (x, y, heading), including the start where there is one; valid [B, T].
  Returns: ([B] lowest speed over valid step pairs (m/s), [B] whether there was one).
  """
  vel = jnp.diff(traj[..., :2], axis=1) / dt                              # [B, T-1, 2]
  th = traj[:, 1:, 2]
  lon = vel[..., 0] * jnp.cos(th) + vel[..., 1] * jnp.sin(th)
  ok = valid[:, 1:] & valid[:, :-1]
  return jnp.where(ok, lon, jnp.inf).min(-1), ok.any(-1)


def sample_diversity(samples_xy, final_valid):
  """How multimodal the predicted futures are: the largest, over agents valid at the final
  step, of the mean pairwise distance between the M samples' final positions. [B] (m).

  samples_xy: [B, M, N, T, 2]; final_valid: [B, N].
  """
  end = samples_xy[:, :, :, -1]                                        # [B, M, N, 2]
  d = jnp.linalg.norm(end[:, :, None] - end[:, None], axis=-1)         # [B, M, M, N]
  m = samples_xy.shape[1]
  spread = d.sum((1, 2)) / max(m * (m - 1), 1)                         # [B, N]
  return jnp.where(final_valid, spread, 0.0).max(-1)


def scored(batch, scored_agents: int):
  """`batch` [B, A, ...] as the metrics read it: the EV and its `scored_agents` nearest
  surrounding agents (rows 1..scored_agents; the data orders them by distance now), the rest
  masked out (`agents_valid`, `future_valid` False). 0 keeps every agent. The model and the
  planner still see every agent: a run that observes more agents (data.num_agents) is scored
  on the same ones as a run that observes fewer (eval.scored_agents)."""
  a = batch.agents_valid.shape[1]
  if scored_agents <= 0 or scored_agents + 1 >= a:
    return batch
  keep = jnp.arange(a) <= scored_agents                                # [A]
  return batch.replace(agents_valid=batch.agents_valid & keep[None, :, None],
                       future_valid=batch.future_valid & keep[None, :, None])
