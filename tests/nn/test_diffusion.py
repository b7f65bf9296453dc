import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan import diffusion


def test_schedules_match_closed_forms():
  k = 100
  cos = diffusion.cosine_schedule(k)
  f = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
  i = np.arange(k)
  betas = np.minimum(1 - f((i + 1) / k) / f(i / k), 0.999)
  np.testing.assert_allclose(cos.betas, betas, rtol=1e-5)
  np.testing.assert_allclose(cos.alpha_bar, np.cumprod(1 - betas), rtol=1e-5)
  # alpha_bar follows f(t) / f(0) wherever beta is not capped
  np.testing.assert_allclose(cos.alpha_bar[:-1], (f((i + 1) / k) / f(0))[:-1], rtol=1e-4)
  lin = diffusion.linear_schedule(k, 1e-4, 0.02)
  np.testing.assert_allclose(lin.betas, np.linspace(1e-4, 0.02, k), rtol=1e-6)
  np.testing.assert_allclose(lin.alpha_bar, np.cumprod(1 - np.linspace(1e-4, 0.02, k)), rtol=1e-5)


def test_q_sample_formula():
  s = diffusion.cosine_schedule(100)
  x0 = jnp.ones((3, 4))
  n = jnp.full((3, 4), 2.0)
  k = jnp.array([0, 50, 99])
  ab = np.asarray(s.alpha_bar)[[0, 50, 99]][:, None]
  np.testing.assert_allclose(diffusion.q_sample(s, x0, k, n), np.broadcast_to(np.sqrt(ab) + 2 * np.sqrt(1 - ab), (3, 4)),
                             rtol=1e-6)


def test_ddim_with_an_oracle_denoiser_recovers_x0_for_any_step_count():
  s = diffusion.cosine_schedule(100)
  x0 = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 7))
  oracle = lambda x, k: x0
  for n in (1, 2, 5, 20, 100):
    for eta in (0.0, 1.0):
      out = diffusion.ddim_sample(oracle, s, x0.shape, jax.random.PRNGKey(n), num_steps=n, eta=eta)
      np.testing.assert_allclose(out, x0, atol=1e-5)


def test_one_ddim_step_equals_the_single_step_sampler():
  s = diffusion.cosine_schedule(100)
  w = jax.random.normal(jax.random.PRNGKey(3), (7, 7))
  den = lambda x, k: jnp.tanh(x @ w) * (1 + k[:, None, None] / 100.0)
  key = jax.random.PRNGKey(4)
  a = diffusion.ddim_sample(den, s, (2, 5, 7), key, num_steps=1)
  b = diffusion.single_step_sample(den, s, (2, 5, 7), key)
  # float32, |x0| <= 2: the scan body and the plain call may fuse the matmul differently
  np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
  # different keys differ, the same key matches
  c = diffusion.ddim_sample(den, s, (2, 5, 7), jax.random.PRNGKey(5), num_steps=4)
  d = diffusion.ddim_sample(den, s, (2, 5, 7), jax.random.PRNGKey(5), num_steps=4)
  e = diffusion.ddim_sample(den, s, (2, 5, 7), jax.random.PRNGKey(6), num_steps=4)
  np.testing.assert_array_equal(c, d)
  assert float(jnp.abs(c - e).max()) > 1e-3


def test_actions_states_round_trip_wraps_heading():
  cur = jnp.array([[1.0, 2.0, 3.1, 0.5, 0.0]])
  states = jnp.array([[[1.5, 2.0, -3.1, 0.6, 0.0], [2.0, 2.1, -3.0, 0.7, 0.1]]])
  act = diffusion.states_to_actions(cur, states)
  assert abs(float(act[0, 0, 2]) - (2 * np.pi - 6.2)) < 1e-5         # wrapped, not -6.2
  back = diffusion.actions_to_states(cur, act)
  np.testing.assert_allclose(np.cos(back[..., 2]), np.cos(states[..., 2]), atol=1e-5)
  np.testing.assert_allclose(back[..., [0, 1, 3, 4]], states[..., [0, 1, 3, 4]], atol=1e-6)


def test_cumulative_loss_scores_the_integrated_error_by_hand():
  """A denoiser off by a constant eps per step: the per-entry loss is eps^2, the cumulative one
  mean_t (t eps)^2 / ((T + 1) / 2) = eps^2 (2T + 1) / 3; i.i.d. errors score alike in both (in
  expectation); masked entries count in neither."""
  sched = diffusion.cosine_schedule(10)
  b, t, eps = 3, 8, 0.1
  x0 = jax.random.normal(jax.random.PRNGKey(0), (b, t, 2))
  key = jax.random.PRNGKey(1)
  biased = lambda x, k: x0 + eps
  per_entry, _ = diffusion.ddpm_loss(biased, sched, x0, jnp.ones((b, t, 1)), key)
  cumulative, _ = diffusion.ddpm_loss(biased, sched, x0, jnp.ones((b, t, 1)), key,
                                      cumulative_axis=1)
  np.testing.assert_allclose(float(per_entry), eps ** 2, rtol=1e-5)
  np.testing.assert_allclose(float(cumulative), eps ** 2 * (2 * t + 1) / 3, rtol=1e-5)
  # the last 3 steps masked: their (huge) errors are ignored, the first 5 count as t = 1..5
  mask = jnp.ones((b, t, 1)).at[:, 5:].set(0.0)
  wild = lambda x, k: x0 + eps + 1e3 * (jnp.arange(t) >= 5)[None, :, None]
  masked, _ = diffusion.ddpm_loss(wild, sched, x0, mask, key, cumulative_axis=1)
  np.testing.assert_allclose(float(masked), eps ** 2 * np.mean(np.arange(1, 6) ** 2) / 4.5,
                             rtol=1e-5)
  # i.i.d. unit errors over many draws: both losses ~1 (the cumulative one's normalisation)
  noise = jax.random.normal(jax.random.PRNGKey(2), (4000, t, 1))
  iid = lambda x, k: jnp.zeros((4000, t, 1)) + noise
  zeros = jnp.zeros((4000, t, 1))
  l_iid, _ = diffusion.ddpm_loss(iid, sched, zeros, jnp.ones((4000, t, 1)), key,
                                 cumulative_axis=1)
  assert abs(float(l_iid) - 1.0) < 0.05, float(l_iid)


def test_preconditioning_is_the_linear_mmse_split_of_x0():
  """For x0 ~ N(0, sd^2): c_skip is the least-squares coefficient of x0 on x_k, c_out^2 the
  variance left, c_in x_k has unit variance (checked by sampling at a low, a middle and the
  highest noise level)."""
  sched = diffusion.cosine_schedule(100)
  sd = 0.3
  k = jnp.array([0, 50, 99])
  x0 = sd * jax.random.normal(jax.random.PRNGKey(0), (3, 200_000))
  x_k = diffusion.q_sample(sched, x0, k, jax.random.normal(jax.random.PRNGKey(1), x0.shape))
  c_in, c_skip, c_out = (np.asarray(c)[:, 0] for c in diffusion.preconditioning(sched, k, sd, 2))
  x0, x_k = np.asarray(x0), np.asarray(x_k)
  coef = (x0 * x_k).mean(1) / (x_k ** 2).mean(1)
  # sampling error of the coefficient: ~sd / sqrt(n) = 7e-4 where c_skip ~ 0
  np.testing.assert_allclose(c_skip, coef, rtol=0.02, atol=3e-3)
  np.testing.assert_allclose(c_out ** 2, ((x0 - c_skip[:, None] * x_k) ** 2).mean(1), rtol=0.02)
  np.testing.assert_allclose(((c_in[:, None] * x_k) ** 2).mean(1), 1.0, rtol=0.02)
  assert c_skip[0] > 0.99 and c_skip[2] < 1e-2 and c_out[2] > 0.99 * sd


def test_temperature_scales_the_initial_noise():
  """With a linear denoiser (the exact one for x0 ~ N(0, sd^2)) DDIM is linear in its initial
  noise, so temperature t scales every sample by t; t = 0 is the one path from x = 0."""
  sched = diffusion.cosine_schedule(100)
  sd = 0.4
  linear = lambda x, k: diffusion.preconditioning(sched, k, sd, x.ndim)[1] * x
  key = jax.random.PRNGKey(3)
  run = lambda t: np.asarray(diffusion.ddim_sample(linear, sched, (4, 6, 2), key, num_steps=10,
                                                   temperature=t))
  full, half, cold = run(1.0), run(0.5), run(0.0)
  assert full.std() > 0.1
  np.testing.assert_allclose(half, 0.5 * full, rtol=1e-4, atol=1e-6)
  np.testing.assert_array_equal(cold, 0.0)


def test_min_snr_weights_cap_the_snr_and_weigh_the_loss_per_step():
  """w_k = min(SNR_k, gamma) / mean (hand-computed from alpha_bar); a denoiser off by eps
  everywhere scores eps^2 times the weight of each sample's drawn step."""
  sched = diffusion.cosine_schedule(20)
  gamma = 5.0
  w = np.asarray(diffusion.min_snr_weights(sched, gamma))
  ab = np.asarray(sched.alpha_bar, np.float64)
  snr = ab / (1 - ab)
  raw = np.minimum(snr, gamma)
  np.testing.assert_allclose(w, raw / raw.mean(), rtol=1e-5)
  assert abs(w.mean() - 1) < 1e-5
  assert w[0] == w.max() and w[-1] < 1e-2 * w[0]          # low noise capped, high noise ~0
  assert (np.diff(w) <= 1e-6).all()                        # non-increasing in the noise level
  # inside a jitted loss the schedule is traced
  traced = jax.jit(lambda ab: diffusion.min_snr_weights(sched._replace(alpha_bar=ab), gamma))
  np.testing.assert_allclose(np.asarray(traced(sched.alpha_bar)), w, rtol=1e-6)
  b, t, eps = 64, 4, 0.3
  x0 = jax.random.normal(jax.random.PRNGKey(0), (b, t, 2))
  seen = []

  def off(x, k):
    seen.append(np.asarray(k))
    return x0 + eps
  loss, _ = diffusion.ddpm_loss(off, sched, x0, jnp.ones((b, t, 1)), jax.random.PRNGKey(3),
                                step_weights=jnp.asarray(w))
  np.testing.assert_allclose(float(loss), eps ** 2 * w[seen[0]].mean(), rtol=1e-5)
  with pytest.raises(ValueError, match='gamma'):
    diffusion.min_snr_weights(sched, 0.0)
  from configs import default
  from jaxplan.nn.predictor import PredictorConfig
  p = default.get_predictor_config()
  p.loss_weighting = 'snr'
  with pytest.raises(ValueError, match="loss_weighting must be one of .* got 'snr'"):
    PredictorConfig.from_config(p)


def test_draw_steps_favours_the_samplers_steps_by_its_share():
  """share 0 is the uniform draw itself (same key, same steps); share 1 draws only the DDIM
  sampler's steps, each about equally often; share 0.5 lands on them with probability
  0.5 + 0.5 n / K. Bounds: 6 binomial standard deviations of N draws."""
  n_train, n = 100, 5
  focus = diffusion.ddim_timesteps(n_train, n)
  key = jax.random.PRNGKey(7)
  big = 20000
  uniform = np.asarray(jax.random.randint(key, (big,), 0, n_train))
  np.testing.assert_array_equal(np.asarray(diffusion.draw_steps(key, big, n_train)), uniform)
  np.testing.assert_array_equal(
      np.asarray(diffusion.draw_steps(key, big, n_train, focus, 0.0)), uniform)
  only = np.asarray(diffusion.draw_steps(key, big, n_train, focus, 1.0))
  assert set(np.unique(only)) == set(focus.tolist())
  freq = np.bincount(only, minlength=n_train)[focus] / big
  assert np.all(np.abs(freq - 1 / n) < 6 * np.sqrt((1 / n) * (1 - 1 / n) / big)), freq
  half = np.asarray(diffusion.draw_steps(key, big, n_train, focus, 0.5))
  assert half.min() >= 0 and half.max() < n_train
  p = 0.5 + 0.5 * n / n_train
  assert abs(np.isin(half, focus).mean() - p) < 6 * np.sqrt(p * (1 - p) / big)
  # the DDPM loss queries the denoiser at the drawn steps
  sched = diffusion.cosine_schedule(n_train)
  x0 = jnp.zeros((64, 3, 2))
  seen = []

  def record(x, k):
    seen.append(np.asarray(k))
    return x
  diffusion.ddpm_loss(record, sched, x0, jnp.ones((64, 3, 1)), key, focus_steps=focus,
                      focus_share=1.0)
  assert set(seen[0].tolist()) <= set(focus.tolist())
  from configs import default
  from jaxplan.nn.predictor import PredictorConfig
  p = default.get_predictor_config()
  p.sampler_step_share = -0.5
  with pytest.raises(ValueError, match='sampler_step_share must be in'):
    PredictorConfig.from_config(p)
