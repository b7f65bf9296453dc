"""M representatives of N >= M sampled joint futures, by k-means (`reduce_samples`).

Not in the paper. A diffusion model's M draws are M independent samples: some land in the
same mode, some in the tails, and each carries the sampler's own noise. Drawing N = K * M and
keeping the M k-means centres of the N (each the mean of its cluster's members) keeps one
future per region of the predictive distribution and averages the noise out of it: the same
idea as the sample clustering of MotionDiffuser (Jiang et al. 2023), here with Lloyd's k-means
started from a plain draw of M (the first M of the N), so that the centres start where M
samples would be and move towards the modes. Measured on configs/synthetic.py:
bench/results/predictor_quality.md (its section "M samples from 3 M draws") and
bench/results/sampler_sweep.md (eta and temperature on it).
"""
import jax
import jax.numpy as jnp

REDUCTIONS = ('mean', 'medoid')


def kmeans(points, weights, init, iters: int):
  """Lloyd's k-means of each batch row's N points, from given initial centres.

  The distance is the weighted squared Euclidean one, sum_d w_d (p_d - c_d)^2: a weight of 0
  leaves a coordinate out (e.g. an agent that does not exist). A centre whose cluster is empty
  keeps its place.

  Args:
    points: [B, N, D]; weights: [B, D] (>= 0); init: [B, K] int, the points the K centres start
      at; iters: Lloyd iterations (assign, then move each centre to its members' mean).
  Returns:
    (centres [B, K, D] (0 where a weight is 0), assign [B, N] int in [0, K): each point's
    nearest final centre).
  """
  k = init.shape[1]
  sw = jnp.sqrt(weights)[:, None]                                     # [B, 1, D]
  p = points * sw

  def nearest(c):                                                     # c [B, K, D] -> [B, N]
    d2 = (jnp.sum(p * p, -1)[:, :, None] - 2 * jnp.einsum('bnd,bkd->bnk', p, c)
          + jnp.sum(c * c, -1)[:, None])
    return jnp.argmin(d2, -1)

  def step(_, c):
    member = jax.nn.one_hot(nearest(c), k, dtype=p.dtype)             # [B, N, K]
    count = member.sum(1)[..., None]                                  # [B, K, 1]
    mean = jnp.einsum('bnk,bnd->bkd', member, p) / jnp.maximum(count, 1.0)
    return jnp.where(count > 0, mean, c)

  c = jax.lax.fori_loop(0, iters, step, jnp.take_along_axis(p, init[..., None], 1))
  return c / jnp.where(sw > 0, sw, 1.0), nearest(c)


def reduce_samples(samples, features, weights, m: int, iters: int, reduction: str = 'mean'):
  """M representatives of N samples: k-means of their features, started at the first M.

  Args:
    samples: [B, N, ...] (e.g. actions [B, N, A, T, 5]; the mean of a cluster's actions is the
      actions of its mean states, `diffusion.actions_to_states` being a cumulative sum);
    features: [B, N, D] what the distance compares (e.g. every agent's positions);
    weights: [B, D] per-feature weights (0 drops one); m <= N; iters: Lloyd iterations;
    reduction: 'mean' (each cluster's mean sample) or 'medoid' (the member nearest its centre).
  Returns:
    [B, m, ...]. A cluster left empty returns the sample it started at.
  """
  b, n = samples.shape[:2]
  if not 1 <= m <= n:
    raise ValueError(f'reduce_samples: m must be in [1, N = {n}], got {m}')
  if reduction not in REDUCTIONS:
    raise ValueError(f'reduce_samples: reduction must be one of {REDUCTIONS}, got {reduction!r}')
  init = jnp.broadcast_to(jnp.arange(m), (b, m))
  centres, assign = kmeans(features, weights, init, iters)
  if reduction == 'medoid':
    d2 = jnp.sum(weights[:, None, None] * (features[:, None] - centres[:, :, None]) ** 2, -1)
    own = assign[:, None, :] == jnp.arange(m)[None, :, None]          # [B, m, N]
    pick = jnp.argmin(jnp.where(own, d2, jnp.inf), -1)                # [B, m]
    pick = jnp.where(own.any(-1), pick, init)
    return jnp.take_along_axis(samples, pick.reshape(pick.shape + (1,) * (samples.ndim - 2)), 1)
  member = jax.nn.one_hot(assign, m, dtype=samples.dtype)             # [B, N, m]
  count = member.sum(1)                                               # [B, m]
  flat = samples.reshape(b, n, -1)
  mean = jnp.einsum('bnk,bnx->bkx', member, flat) / jnp.maximum(count, 1.0)[..., None]
  mean = jnp.where(count[..., None] > 0, mean, flat[:, :m])
  return mean.reshape((b, m) + samples.shape[2:])
