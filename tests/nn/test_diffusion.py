import jax
import jax.numpy as jnp
import numpy as np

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
