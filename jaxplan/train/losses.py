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
  scored = jnp.arange(future.shape[1]) == 0
  scored = jnp.where(scored, include_ev, include_agents)
  valid = future_valid & agents_valid[:, :, -1:] & scored[None, :, None]
  return trajectory_loss(pred_states[..., :2], future[..., :2], valid)


def planning_loss(plan_states, ev_future, ev_future_valid):
  """Planned EV positions [B, T, >=2] against the logged EV future [B, T, >=2], valid [B, T]."""
  return trajectory_loss(plan_states[..., :2], ev_future[..., :2], ev_future_valid)


def total_loss(terms: dict, weights) -> jnp.ndarray:
  """sum_k weights[k] * terms[k] over the terms present (weights: a mapping name -> float)."""
  return sum(weights[k] * v for k, v in terms.items() if weights.get(k, 0.0) != 0.0)
