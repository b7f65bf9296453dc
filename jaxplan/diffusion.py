"""DDPM training in the x0 parameterisation and DDIM sampling under `lax.scan`.

K diffusion steps, k = 0..K-1, with alpha_bar_k the cumulative product of (1 - beta).
  q_sample:  x_k = sqrt(alpha_bar_k) x0 + sqrt(1 - alpha_bar_k) eps
  DDIM step from k to k' < k given the model's x0:
    eps_hat = (x_k - sqrt(ab_k) x0) / sqrt(1 - ab_k)
    sigma   = eta sqrt((1 - ab_k') / (1 - ab_k)) sqrt(1 - ab_k / ab_k')
    x_k'    = sqrt(ab_k') x0 + sqrt(1 - ab_k' - sigma^2) eps_hat + sigma z
  with ab at the final step set to 1 (so the last step returns x0 itself).
Timesteps are spaced "trailing": (K - 1) - i * (K // n), i = 0..n-1, so one step starts from
k = K - 1 and equals the single-step sampler used in joint training.
"""
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Schedule(NamedTuple):
  betas: jax.Array        # [K]
  alpha_bar: jax.Array    # [K]

  @property
  def num_steps(self) -> int:
    return self.betas.shape[0]


def cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> Schedule:
  """Nichol & Dhariwal's cosine schedule (diffusers' squaredcos_cap_v2):
  alpha_bar(t) = cos((t + s) / (1 + s) * pi / 2)^2, beta_i = min(1 - ab((i+1)/K) / ab(i/K), max)."""
  f = lambda t: np.cos((t + s) / (1 + s) * np.pi / 2) ** 2
  i = np.arange(num_steps)
  betas = np.minimum(1 - f((i + 1) / num_steps) / f(i / num_steps), max_beta)
  return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1 - betas), jnp.float32))


def linear_schedule(num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> Schedule:
  """beta linear from beta_start to beta_end (DDPM)."""
  betas = np.linspace(beta_start, beta_end, num_steps)
  return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1 - betas), jnp.float32))


SCHEDULES = {'cosine': cosine_schedule, 'linear': linear_schedule}


def q_sample(schedule: Schedule, x0, k, noise):
  """Noisy sample x_k. x0, noise [B, ...]; k [B] int."""
  ab = schedule.alpha_bar[k].reshape((-1,) + (1,) * (x0.ndim - 1))
  return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * noise


def preconditioning(schedule: Schedule, k, sigma_data: float, ndim: int):
  """EDM's (Karras et al. 2022) denoiser scalings in the variance-preserving form, for x0 of
  standard deviation sigma_data and x_k = a x0 + b eps (a = sqrt(ab_k), b = sqrt(1 - ab_k)):
  var = a^2 sigma_data^2 + b^2 (x_k's variance); c_in = 1 / sqrt(var); c_skip = a sigma_data^2
  / var (the linear MMSE estimate of x0 is c_skip x_k); c_out = b sigma_data / sqrt(var) (the
  standard deviation of what remains). k [B] -> three arrays [B, 1, ...] of rank ndim."""
  ab = schedule.alpha_bar[k].reshape((-1,) + (1,) * (ndim - 1))
  a, b = jnp.sqrt(ab), jnp.sqrt(1.0 - ab)
  var = ab * sigma_data ** 2 + (1.0 - ab)
  return 1.0 / jnp.sqrt(var), a * sigma_data ** 2 / var, b * sigma_data / jnp.sqrt(var)


def min_snr_weights(schedule: Schedule, gamma: float = 5.0):
  """Min-SNR-gamma loss weights of the x0 parameterisation (Hang et al., ICCV 2023):
  w_k = min(SNR_k, gamma), SNR_k = ab_k / (1 - ab_k), divided by their mean over the K steps so
  that the weighted loss stays on the scale of the uniform one. [K]

  With uniform weights the x0 loss is dominated by the high-noise steps, whose error is mostly
  irreducible (x0 can only be predicted as its conditional mean there); min-SNR lowers them in
  proportion to their SNR and caps the nearly noise-free steps at gamma."""
  if not gamma > 0:
    raise ValueError(f'min_snr_weights: gamma must be > 0, got {gamma}')
  ab = schedule.alpha_bar                       # may be traced (a schedule inside a jitted loss)
  w = jnp.minimum(ab / jnp.maximum(1.0 - ab, 1e-12), gamma)
  return w / jnp.mean(w)


def draw_steps(key, n: int, num_steps: int, focus_steps=None, focus_share: float = 0.0):
  """The diffusion steps k [n] int32 of n training samples: uniform over 0..num_steps-1 (the
  paper), except that with probability focus_share a sample's k is drawn uniformly from
  focus_steps (static ints, e.g. `ddim_timesteps`: the steps a sampler queries) instead. At
  focus_share 0 (or focus_steps None) it is exactly the uniform draw of `key`."""
  k = jax.random.randint(key, (n,), 0, num_steps)
  if focus_steps is None or not focus_share > 0:
    return k
  focus = jnp.asarray(np.asarray(focus_steps), jnp.int32)
  pick_key, which_key = jax.random.split(jax.random.fold_in(key, 1))
  pick = jax.random.bernoulli(pick_key, focus_share, (n,))
  return jnp.where(pick, focus[jax.random.randint(which_key, (n,), 0, focus.shape[0])], k)


def ddpm_loss(denoise_fn: Callable, schedule: Schedule, x0, mask, key, cumulative_axis=None,
              step_weights=None, focus_steps=None, focus_share: float = 0.0):
  """x0-parameterised denoising loss: mean over valid entries of w_k (denoise(x_k, k) - x0)^2.

  denoise_fn(x_k [B, ...], k [B]) -> x0_hat [B, ...]; mask broadcastable to x0 (1 = counts).
  cumulative_axis: None scores the error of each entry. An axis (x0 holds per-step increments
  along it, e.g. actions along time) scores the cumulative error instead, i.e. the error of the
  states the increments integrate to: e_t = sum_{s <= t} mask_s (x0_hat_s - x0_s), divided by
  sqrt((n + 1) / 2) so that i.i.d. per-step errors score as in the per-entry loss (n the axis'
  length). A constant per-step bias then costs (2n + 1) / 3 times more than in the per-entry
  loss, as it does in the integrated trajectory. The minimiser (the conditional mean of x0) is
  the same; what changes is which errors a finite network and training budget reduce first.
  step_weights: None (w_k = 1) or [K] weights per diffusion step (e.g. `min_snr_weights`).
  focus_steps, focus_share: where the diffusion steps are drawn (`draw_steps`; default: uniform).
  Returns (loss, x0_hat).
  """
  k_key, n_key = jax.random.split(key)
  k = draw_steps(k_key, x0.shape[0], schedule.num_steps, focus_steps, focus_share)
  noise = jax.random.normal(n_key, x0.shape, x0.dtype)
  x0_hat = denoise_fn(q_sample(schedule, x0, k, noise), k)
  weights = (None if step_weights is None
             else step_weights[k].reshape((-1,) + (1,) * (x0.ndim - 1)))
  return masked_square_error(x0_hat - x0, mask, cumulative_axis, weights), x0_hat


def masked_square_error(err, mask, cumulative_axis=None, weights=None):
  """Mean over valid entries of the squared error `err` (mask broadcastable to it, 1 =
  counts), per entry or, along `cumulative_axis`, cumulative as in `ddpm_loss`; `weights`
  broadcastable to err multiplies the squares."""
  mask = jnp.broadcast_to(mask, err.shape).astype(err.dtype)
  err = err * mask
  if cumulative_axis is not None:
    n = err.shape[cumulative_axis]
    err = jnp.cumsum(err, cumulative_axis) * mask / np.sqrt((n + 1) / 2)
  sq = err ** 2
  if weights is not None:
    sq = sq * weights
  return jnp.sum(sq) / jnp.maximum(jnp.sum(mask), 1.0)


def ddim_timesteps(num_train: int, num_inference: int):
  """Trailing spacing: [(K-1) - i * (K // n) for i < n] (static numpy)."""
  if not 1 <= num_inference <= num_train:
    raise ValueError(f'ddim: num_inference must be in [1, {num_train}], got {num_inference}')
  return (num_train - 1) - np.arange(num_inference) * (num_train // num_inference)


def ddim_sample(denoise_fn: Callable, schedule: Schedule, shape, key, *, num_steps: int = 20,
                eta: float = 0.0, clip: float = None, temperature: float = 1.0):
  """DDIM sampling from pure noise, as a `lax.scan` over the timesteps.

  denoise_fn(x_k, k [B]) -> x0_hat, same shape as x_k [B, ...]. Returns x0 [B, ...].
  temperature scales the initial noise (1: DDIM; < 1 draws from a narrower distribution, 0 the
  one deterministic path from x = 0).
  """
  steps = ddim_timesteps(schedule.num_steps, num_steps)
  prev = np.r_[steps[1:], -1]
  ab = schedule.alpha_bar
  noise_key, key = jax.random.split(key)
  x = temperature * jax.random.normal(noise_key, shape)
  b = shape[0]

  def body(x, inp):
    k, kp, step_key = inp
    x0 = denoise_fn(x, jnp.full((b,), k, jnp.int32))
    if clip is not None:
      x0 = jnp.clip(x0, -clip, clip)
    ab_k = ab[k]
    ab_p = jnp.where(kp >= 0, ab[jnp.maximum(kp, 0)], 1.0)
    eps = (x - jnp.sqrt(ab_k) * x0) / jnp.sqrt(1.0 - ab_k)
    sigma = eta * jnp.sqrt((1 - ab_p) / (1 - ab_k)) * jnp.sqrt(1 - ab_k / ab_p)
    z = jax.random.normal(step_key, x.shape)
    x_prev = jnp.sqrt(ab_p) * x0 + jnp.sqrt(jnp.maximum(1 - ab_p - sigma ** 2, 0.0)) * eps + sigma * z
    return x_prev, None

  keys = jax.random.split(key, len(steps))
  x, _ = jax.lax.scan(body, x, (jnp.asarray(steps, jnp.int32), jnp.asarray(prev, jnp.int32), keys))
  return x


def single_step_sample(denoise_fn: Callable, schedule: Schedule, shape, key, clip: float = None):
  """One denoising call from pure noise at k = K - 1 (joint training). Returns x0 [B, ...]."""
  noise_key, _ = jax.random.split(key)
  x = jax.random.normal(noise_key, shape)
  x0 = denoise_fn(x, jnp.full((shape[0],), schedule.num_steps - 1, jnp.int32))
  return x0 if clip is None else jnp.clip(x0, -clip, clip)


def actions_to_states(current, actions):
  """States by cumulative sum of actions from the current state. current [..., 5],
  actions [..., T, 5] -> [..., T, 5]."""
  return current[..., None, :] + jnp.cumsum(actions, axis=-2)


def states_to_actions(current, states):
  """Inverse of `actions_to_states`: per-step differences [..., T, 5], the heading difference
  wrapped to [-pi, pi) (the cumulative sum then gives an unwrapped, equivalent heading)."""
  prev = jnp.concatenate([current[..., None, :], states[..., :-1, :]], axis=-2)
  d = states - prev
  return d.at[..., 2].set((d[..., 2] + jnp.pi) % (2 * jnp.pi) - jnp.pi)
