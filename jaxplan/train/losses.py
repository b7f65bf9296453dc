"""Training losses (DESIGN.md section 1, Training): pure functions of arrays, masks respected.

Smooth-L1 over every valid step plus the final step once more (DIPP's and the paper's "all steps +
final"), averaged over valid trajectories; padded agents and invalid steps contribute nothing.
"""
import jax.numpy as jnp


def smooth_l1(x, beta: float = 1.0):
  """Elementwise Huber-style smooth-L1 (torch's default beta = 1)."""
  ax = jnp.abs(x)
  return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def trajectory_loss(pred, target, valid):
  """Smooth-L1 over all valid steps + the last valid step again.

  Args:
    pred, target: [..., T, D] positions (or any per-step features).
    valid: [..., T] bool.

  Returns:
    Scalar: mean over valid steps of the summed-over-D smooth-L1, plus the mean over trajectories
    whose final step is valid of the final-step smooth-L1. 0 where nothing is valid.
  """
  safe = jnp.where(valid[..., None], pred - target, 0.0)            # NaNs in padding stay out
  err = smooth_l1(safe).sum(-1)                                         # [..., T]
  v = valid.astype(err.dtype)
  all_steps = err.sum() / jnp.maximum(v.sum(), 1.0)
  final = err[..., -1].sum() / jnp.maximum(v[..., -1].sum(), 1.0)
  return all_steps + final


def prediction_loss(pred_states, future, future_valid, agents_valid, include_ev: bool = True,
                    include_agents: bool = True):
  """Predicted positions of the agents against the log.

  The EV (agent 0) is scored too by default: in joint training its predicted actions also feed
  the control MLP, and without this term the planning gradient turns them into a free latent
  code (measured: EV predictions 20+ m off after 300 joint steps), which breaks the IL baselines
  that read the EV's predicted trajectory. include_ev=False scores the surrounding agents only
  (the paper); include_agents=False the EV only (the surrounding agents then keep only the DDPM
  loss).

  Args:
    pred_states: [B, A, T, >=2] predicted states (EV at index 0).
    future: [B, A, T, 5] ground truth; future_valid: [B, A, T]; agents_valid: [B, A, H].

  Returns a scalar (0 when nothing is scored).
  """
  valid = _scored_mask(future, future_valid, agents_valid, include_ev, include_agents)
  return trajectory_loss(pred_states[..., :2], future[..., :2], valid)


def _scored_mask(future, future_valid, agents_valid, include_ev, include_agents):
  scored = jnp.arange(future.shape[1]) == 0
  scored = jnp.where(scored, include_ev, include_agents)
  return future_valid & agents_valid[:, :, -1:] & scored[None, :, None]


def _trajectory_norm(d, valid):
  """Euclidean norm of a trajectory difference d [..., T, 2] over its valid steps [..., T]:
  sqrt(mean over valid steps of |d_t|^2 + |d_T|^2 where the last step is valid), the last step
  weighted once more as in `trajectory_loss`. +1e-6 inside the root keeps the gradient finite
  where two samples coincide."""
  v = valid.astype(d.dtype)
  sq = jnp.sum(d * d, -1)
  mean_sq = jnp.sum(sq * v, -1) / jnp.maximum(v.sum(-1), 1.0)
  return jnp.sqrt(mean_sq + sq[..., -1] * v[..., -1] + 1e-6)


def energy_prediction_loss(pred_states, future, future_valid, agents_valid,
                           include_ev: bool = True, include_agents: bool = True):
  """The energy score of M predicted samples against the logged future, per agent:

      ES = 1/M sum_i ||X_i - y|| - 1/(2 M (M - 1)) sum_{i != j} ||X_i - X_j||

  (Gneiting & Raftery 2007), ||.|| `_trajectory_norm` over the agent's valid steps, averaged
  over the scored agents (the same agents `prediction_loss` scores). A proper scoring rule: its
  expectation over the future given the past is minimised by the true conditional distribution,
  while a loss on each sample alone (`prediction_loss`, the paper's) is minimised by collapsing
  every sample onto the conditional median. With M = 1 it is the norm of the error.

  Args:
    pred_states: [B, M, A, T, >=2] predicted states (EV at agent 0).
    future: [B, A, T, 5]; future_valid: [B, A, T]; agents_valid: [B, A, H].

  Returns a scalar in metres (0 when nothing is scored).
  """
  valid = _scored_mask(future, future_valid, agents_valid, include_ev, include_agents)
  x = pred_states[..., :2]
  m = x.shape[1]
  safe = lambda d: jnp.where(valid[:, None, ..., None], d, 0.0)
  err = _trajectory_norm(safe(x - future[:, None, ..., :2]), valid[:, None])     # [B, M, A]
  score = err.mean(1)
  if m > 1:
    pair = _trajectory_norm(jnp.where(valid[:, None, None, ..., None],
                                      x[:, :, None] - x[:, None], 0.0),
                            valid[:, None, None])                               # [B, M, M, A]
    off = 1.0 - jnp.eye(m, dtype=pair.dtype)[None, :, :, None]
    score = score - 0.5 * jnp.sum(pair * off, (1, 2)) / (m * (m - 1))
  agent = jnp.any(valid, -1).astype(score.dtype)                                # [B, A]
  return jnp.sum(score * agent) / jnp.maximum(agent.sum(), 1.0)


def planning_loss(plan_states, ev_future, ev_future_valid):
  """Planned EV positions [B, T, >=2] against the logged EV future [B, T, >=2], valid [B, T]."""
  return trajectory_loss(plan_states[..., :2], ev_future[..., :2], ev_future_valid)


def total_loss(terms: dict, weights) -> jnp.ndarray:
  """sum_k weights[k] * terms[k] over the terms present (weights: a mapping name -> float)."""
  return sum(weights[k] * v for k, v in terms.items() if weights.get(k, 0.0) != 0.0)
