"""jaxplan.clustering: k-means against a numpy Lloyd, hand cases, and the sample reduction."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan import clustering


def lloyd_numpy(points, weights, init, iters):
  """Reference: one batch row, loops; an empty cluster keeps its centre."""
  c = points[init].copy()
  for _ in range(iters + 1):
    d2 = (weights * (points[:, None] - c[None]) ** 2).sum(-1)           # [N, K]
    assign = d2.argmin(1)
    if _ == iters:
      break
    for k in range(len(c)):
      if (assign == k).any():
        c[k] = points[assign == k].mean(0)
  return c, assign


def test_kmeans_matches_a_numpy_lloyd_on_random_points():
  rng = np.random.default_rng(0)
  centres = rng.normal(0, 5, (4, 6))                                  # 4 well-apart blobs
  pts = np.stack([centres[rng.integers(0, 4, 40)] + rng.normal(0, 0.5, (40, 6))
                  for _ in range(3)])                                  # [3, 40, 6]
  w = rng.uniform(0.5, 2.0, (3, 6))
  w[1, 2] = 0.0                                                        # one coordinate left out
  init = np.stack([rng.choice(40, 5, replace=False) for _ in range(3)])
  c, assign = jax.jit(clustering.kmeans, static_argnums=3)(pts, w, init, 6)
  for b in range(3):
    c_ref, a_ref = lloyd_numpy(pts[b], w[b], init[b], 6)
    np.testing.assert_array_equal(np.asarray(assign[b]), a_ref)
    keep = w[b] > 0
    np.testing.assert_allclose(np.asarray(c[b])[:, keep], c_ref[:, keep], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(c[b])[:, ~keep], 0.0)


def test_kmeans_finds_the_two_means_from_a_start_inside_one_cluster():
  # 1-D: {0, 1, 2} and {10, 12}; both centres start in the first cluster (at 0 and 2)
  pts = jnp.array([[[0.0], [1.0], [2.0], [10.0], [12.0]]])
  c, assign = clustering.kmeans(pts, jnp.ones((1, 1)), jnp.array([[0, 2]]), 5)
  np.testing.assert_allclose(np.sort(np.asarray(c[0, :, 0])), [1.0, 11.0], atol=1e-6)
  assert len(set(np.asarray(assign[0, :3]))) == 1 and len(set(np.asarray(assign[0, 3:]))) == 1
  assert assign[0, 0] != assign[0, 3]


def test_a_zero_weight_coordinate_does_not_move_the_assignment():
  # the points differ by a huge offset in coordinate 1, which has weight 0
  pts = jnp.array([[[0.0, 0.0], [0.1, 1e3], [5.0, -1e3], [5.1, 0.0]]])
  _, assign = clustering.kmeans(pts, jnp.array([[1.0, 0.0]]), jnp.array([[0, 2]]), 3)
  np.testing.assert_array_equal(np.asarray(assign[0]), [0, 0, 1, 1])


def test_reduce_samples_means_medoids_and_an_empty_cluster():
  # 4 samples of shape [2]: two near (0, 0), two near (10, 0); features = the samples
  s = jnp.array([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [12.0, 0.0]]])
  w = jnp.ones((1, 2))
  mean = clustering.reduce_samples(s, s, w, 2, 4, 'mean')
  np.testing.assert_allclose(np.sort(np.asarray(mean[0, :, 0])), [0.5, 11.0], atol=1e-6)
  med = clustering.reduce_samples(s, s, w, 2, 4, 'medoid')
  # the medoid is a member: 0 or 1 for the first cluster (tie at 0.5), 10 or 12 for the second
  got = sorted(np.asarray(med[0, :, 0]).tolist())
  assert got[0] in (0.0, 1.0) and got[1] in (10.0, 12.0)
  # identical features: every sample joins the first centre (ties go to the lower index), and
  # the second, never given a member, returns the sample it started at
  f = jnp.zeros((1, 3, 2))
  d = jnp.array([[[1.0], [2.0], [6.0]]])
  out = clustering.reduce_samples(d, f, w, 2, 3, 'mean')
  np.testing.assert_allclose(np.asarray(out[0, :, 0]), [3.0, 2.0], atol=1e-6)
  med = clustering.reduce_samples(d, f, w, 2, 3, 'medoid')
  np.testing.assert_allclose(np.asarray(med[0, :, 0]), [1.0, 2.0])


def test_reduce_samples_averages_whole_samples_by_their_features():
  # the features decide the clusters; every trailing axis of the samples is averaged
  rng = np.random.default_rng(1)
  feats = np.concatenate([rng.normal(0, 0.1, (1, 3, 2)), rng.normal(8, 0.1, (1, 3, 2))], 1)
  samples = rng.normal(size=(1, 6, 2, 3, 5))
  out = clustering.reduce_samples(jnp.asarray(samples), jnp.asarray(feats), jnp.ones((1, 2)), 2,
                                  3, 'mean')
  got = np.asarray(out[0])
  want = np.stack([samples[0, :3].mean(0), samples[0, 3:].mean(0)])
  if not np.allclose(got[0], want[0], atol=1e-5):          # the clusters in either order
    want = want[::-1]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_reduce_samples_refuses_bad_arguments():
  s = jnp.zeros((1, 3, 2))
  with pytest.raises(ValueError, match='m must be in'):
    clustering.reduce_samples(s, s, jnp.ones((1, 2)), 4, 1)
  with pytest.raises(ValueError, match='reduction must be one of'):
    clustering.reduce_samples(s, s, jnp.ones((1, 2)), 2, 1, 'median')
