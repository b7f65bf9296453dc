import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.train import losses


def _ref_smooth_l1(x):
  ax = np.abs(x)
  return np.where(ax < 1, 0.5 * x * x, ax - 0.5)


def test_smooth_l1_matches_numpy_and_is_continuous():
  x = np.linspace(-3, 3, 601)
  np.testing.assert_allclose(losses.smooth_l1(jnp.asarray(x)), _ref_smooth_l1(x), atol=1e-6)
  assert abs(float(losses.smooth_l1(jnp.float32(1.0 - 1e-6))) - 0.5) < 1e-5


def test_trajectory_loss_hand_case_with_mask_and_nan_padding():
  # 2 trajectories, 3 steps, 1-D; the second trajectory is valid only at step 0.
  pred = np.array([[[0.5], [2.0], [3.0]], [[1.0], [np.nan], [np.nan]]], np.float32)
  tgt = np.zeros_like(pred)
  valid = np.array([[True, True, True], [True, False, False]])
  # valid errors: 0.125, 1.5, 2.5, 0.5 -> mean 1.15625; final: only traj 0 -> 2.5
  got = float(losses.trajectory_loss(jnp.asarray(pred), jnp.asarray(tgt), jnp.asarray(valid)))
  assert np.isfinite(got)
  np.testing.assert_allclose(got, (0.125 + 1.5 + 2.5 + 0.5) / 4 + 2.5, rtol=1e-6)
  assert float(losses.trajectory_loss(jnp.asarray(pred), jnp.asarray(tgt),
                                      jnp.zeros_like(valid))) == 0.0


def test_prediction_loss_skips_invalid_agents_and_optionally_the_ev():
  rng = np.random.default_rng(0)
  b, a, t = 2, 4, 5
  future = rng.normal(size=(b, a, t, 5)).astype(np.float32)
  pred = future[..., :2].copy()
  fv = np.ones((b, a, t), bool)
  av = np.ones((b, a, 3), bool)
  assert float(losses.prediction_loss(pred, future, fv, av)) == 0.0
  av[:, 2, -1] = False                   # agent 2 invalid at the current step
  pred[:, 2] += 10.0
  assert float(losses.prediction_loss(pred, future, fv, av)) == 0.0
  pred[1, 3, 2, 0] += 0.5                # one valid error of 0.5 -> 0.125 over 2*3*5 steps
  np.testing.assert_allclose(float(losses.prediction_loss(pred, future, fv, av)),
                             0.125 / 30, rtol=1e-5)
  pred[:, 0] += 10.0                     # the EV counts unless excluded
  assert float(losses.prediction_loss(pred, future, fv, av)) > 1.0
  np.testing.assert_allclose(float(losses.prediction_loss(pred, future, fv, av, False)),
                             0.125 / 20, rtol=1e-5)
  # EV only: its error of 10 m in x and y on each of 2 x 5 steps, plus the final step again
  ev_only = float(losses.prediction_loss(pred, future, fv, av, True, False))
  np.testing.assert_allclose(ev_only, 2 * 9.5 + 2 * 9.5, rtol=1e-5)
  pred[:, 0] -= 10.0
  assert float(losses.prediction_loss(pred, future, fv, av, True, False)) < 1e-9   # +10 -10
  assert float(losses.prediction_loss(pred, future, fv, av, False, False)) == 0.0


def test_total_loss_weights_and_skips_zero_terms():
  terms = {'prediction': jnp.float32(2.0), 'cost': jnp.float32(np.nan), 'planning': 3.0}
  got = losses.total_loss(terms, {'prediction': 0.5, 'cost': 0.0, 'planning': 2.0})
  assert float(got) == 7.0


def _es_numpy(x, y):
  """Energy score of samples x [M, D] against y [D] with the Euclidean norm."""
  m = len(x)
  a = np.mean(np.linalg.norm(x - y, axis=-1))
  if m == 1:
    return a
  pair = np.linalg.norm(x[:, None] - x[None], axis=-1)
  return a - 0.5 * pair.sum() / (m * (m - 1))


def test_energy_prediction_loss_matches_numpy_with_the_final_step_weighted_twice():
  rng = np.random.default_rng(0)
  b, m, a, t = 2, 3, 3, 4
  pred = rng.normal(size=(b, m, a, t, 2)).astype(np.float32)
  future = rng.normal(size=(b, a, t, 5)).astype(np.float32)
  fv = np.ones((b, a, t), bool)
  fv[0, 1, 2:] = False                      # agent 1 of scene 0 valid for 2 steps
  av = np.ones((b, a, 2), bool)
  av[1, 2, -1] = False                      # agent 2 of scene 1 not valid now: not scored
  got = float(losses.energy_prediction_loss(pred, future, fv, av))
  want = []
  for i in range(b):
    for j in range(a):
      if not av[i, j, -1]:
        continue
      v = fv[i, j]
      # the norm sqrt(mean_t |d_t|^2 + |d_T|^2 [T valid]) is Euclidean on the vector
      # (d_t / sqrt(n) for valid t, d_T if valid)
      feats = lambda z: np.concatenate([z[v].ravel() / np.sqrt(v.sum()),
                                        z[-1] if v[-1] else np.zeros(2)])
      want.append(_es_numpy(np.stack([feats(pred[i, k, j]) for k in range(m)]),
                            feats(future[i, j, :, :2])))
  np.testing.assert_allclose(got, np.mean(want), rtol=1e-4, atol=1e-5)
  # coinciding samples (a collapsed set) and a sample on the log keep the gradient finite
  pred[:, 1] = pred[:, 0]
  pred[:, 2, :, :, :2] = future[:, :, :, :2]
  g = jax.grad(lambda x: losses.energy_prediction_loss(x, future, fv, av))(jnp.asarray(pred))
  assert np.all(np.isfinite(g)) and np.abs(g).max() > 0


def test_energy_score_is_minimised_by_the_true_spread_where_per_sample_l1_collapses():
  """Samples mu + sigma * z (z ~ N(0, I) drawn afresh each step, M = 8, as the joint stage
  draws fresh noise) fitted by SGD to y ~ N(0, I) in 2-D: the energy score recovers sigma = 1
  and mu = 0; the per-sample smooth-L1 (the paper's L_pred) drives sigma towards 0."""
  m, n = 8, 256
  fv = jnp.ones((n, 1, 1), bool)
  av = jnp.ones((n, 1, 1), bool)

  def loss(theta, key, score):
    kz, ky = jax.random.split(key)
    z = jax.random.normal(kz, (n, m, 2))
    ys = jnp.zeros((n, 1, 1, 5)).at[..., :2].set(jax.random.normal(ky, (n, 1, 1, 2)))
    return score((theta[:2] + jnp.exp(theta[2]) * z)[:, :, None, None, :], ys)

  def fit(score):
    g = jax.jit(jax.grad(lambda th, k: loss(th, k, score)))
    theta, tail = jnp.asarray([0.5, -0.5, 0.0], jnp.float32), []
    for i in range(300):
      theta = theta - 0.2 * g(theta, jax.random.key(i))
      tail.append(theta)
    return np.mean(np.stack(tail[200:]), 0)        # Polyak average of the last 100 iterates

  es = fit(lambda x, y: losses.energy_prediction_loss(x, y, fv, av))
  l1 = fit(lambda x, y: jnp.mean(jax.vmap(lambda s: losses.prediction_loss(s, y, fv, av), 1)(x)))
  assert 0.85 < np.exp(es[2]) < 1.15, np.exp(es[2])
  assert np.linalg.norm(es[:2]) < 0.15, es[:2]
  assert np.exp(l1[2]) < 0.2, np.exp(l1[2])
