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
