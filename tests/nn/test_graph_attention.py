import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.nn.graph_attention import (graph_attention, graph_attention_stack, init_gat_layer,
                                        neighbour_lists, sparse_graph_attention)

D, HEADS, L = 8, 2, 7
# the two layouts: dense over all pairs (0), neighbour lists of L - 1 (any graph on L nodes)
LAYOUTS = [0, L - 1]


def _layers(n=2, seed=0, types=5):
  return [init_gat_layer(k, D, HEADS, types) for k in jax.random.split(jax.random.PRNGKey(seed), n)]


def _chain():
  """0 -> 1 -> 2 -> 3 -> 4 (successor, with predecessor back-edges); 5, 6 isolated."""
  e = np.zeros((L, L), np.int32)
  for i in range(4):
    e[i, i + 1], e[i + 1, i] = 1, 2
  return e


def _run(layers, h, e, mask, k=0):
  return np.asarray(graph_attention_stack(layers, jnp.asarray(h), jnp.asarray(e), jnp.asarray(mask),
                                          k))


@pytest.mark.parametrize('k', LAYOUTS)
def test_unreachable_nodes_do_not_influence(k):
  rng = np.random.default_rng(0)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(2)
  base = _run(layers, h, e, mask, k)
  far = h.copy()
  far[3] += 5.0                       # 3 hops from node 0: outside 2 layers
  far[5] += 5.0                       # no path at all
  out = _run(layers, far, e, mask, k)
  np.testing.assert_allclose(out[0], base[0], atol=1e-6)
  near = h.copy()
  near[2] += 5.0                      # 2 hops: inside
  assert np.abs(_run(layers, near, e, mask, k)[0] - base[0]).max() > 1e-3


@pytest.mark.parametrize('k', LAYOUTS)
def test_permuting_nodes_permutes_outputs(k):
  rng = np.random.default_rng(1)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  mask[6] = False
  perm = rng.permutation(L)
  layers = _layers(2)
  base = _run(layers, h, e, mask, k)
  out = _run(layers, h[perm], e[np.ix_(perm, perm)], mask[perm], k)
  np.testing.assert_allclose(out, base[perm], rtol=1e-5, atol=1e-5)   # float32, sums reordered


@pytest.mark.parametrize('k', LAYOUTS)
def test_edge_types_matter_and_padding_is_inert(k):
  rng = np.random.default_rng(2)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(1)
  base = _run(layers, h, e, mask, k)
  swapped = np.where(e == 1, 2, np.where(e == 2, 1, e))
  assert np.abs(_run(layers, h, swapped, mask, k) - base)[:5].max() > 1e-3
  # a padded node connected to real ones changes nothing, whatever its features
  mask[4] = False
  pad = _run(layers, h, e, mask, k)
  h2 = h.copy()
  h2[4] = 1e3
  np.testing.assert_allclose(_run(layers, h2, e, mask, k), pad, atol=1e-6)
  assert np.all(pad[4] == 0)


def _reference_layer(p, h, e, mask):
  """The module docstring's formula, node by node in float64 numpy."""
  w, a_src, a_dst = (np.asarray(p[k], np.float64) for k in ('w', 'a_src', 'a_dst'))
  heads, dh = a_dst.shape
  out = np.zeros_like(h, np.float64)
  for i in np.flatnonzero(mask):
    nbrs = [(j, 0 if j == i else int(e[i, j])) for j in range(len(h))
            if mask[j] and (j == i or e[i, j] > 0)]
    zi = (h[i] @ w[0]).reshape(heads, dh)
    zs = np.stack([(h[j] @ w[t]).reshape(heads, dh) for j, t in nbrs])           # [K, heads, dh]
    s = np.stack([np.sum(a_dst * zi, -1) + np.sum(a_src[t] * zs[k], -1)
                  for k, (_, t) in enumerate(nbrs)])                                 # [K, heads]
    s = np.where(s > 0, s, 0.2 * s)
    alpha = np.exp(s - s.max(0)) / np.exp(s - s.max(0)).sum(0)
    agg = np.einsum('kh,khd->hd', alpha, zs).reshape(-1)
    out[i] = np.where(agg > 0, agg, np.expm1(agg)) + h[i]
  return out


@pytest.mark.parametrize('types', [5, 6])    # 6: with the lane graph's CONFLICT edges
def test_layer_matches_a_node_by_node_reference_batched_or_not(types):
  rng = np.random.default_rng(3)
  b = 3
  h = rng.normal(size=(b, L, D)).astype(np.float32)
  e = rng.integers(1, types, size=(b, L, L)) * (rng.random((b, L, L)) < 0.3)
  mask = rng.random((b, L)) < 0.8
  mask[:, 0] = True
  (p,) = _layers(1, seed=4, types=types)
  batched = np.asarray(jax.jit(graph_attention)(p, jnp.asarray(h), jnp.asarray(e),
                                                jnp.asarray(mask)))
  sparse = np.asarray(jax.jit(graph_attention_stack, static_argnums=4)(
      [p], jnp.asarray(h), jnp.asarray(e), jnp.asarray(mask), L - 1))
  for k in range(b):
    ref = _reference_layer(p, h[k].astype(np.float64), e[k], mask[k])
    one = np.asarray(graph_attention(p, jnp.asarray(h[k]), jnp.asarray(e[k]),
                                     jnp.asarray(mask[k])))
    # float32 against float64: products of O(1) terms summed over <= L neighbours
    np.testing.assert_allclose(batched[k], ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(one, ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(sparse[k], ref, rtol=1e-4, atol=1e-4)
    assert np.all(batched[k][~mask[k]] == 0) and np.all(sparse[k][~mask[k]] == 0)


@pytest.mark.parametrize('k', [0, 2])     # 2: the chain's degree, so a dropped edge must not count
def test_an_edge_type_without_projections_is_dropped(k):
  """5-type params given a CONFLICT edge (type 5) act as if it were absent."""
  rng = np.random.default_rng(5)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(1)
  with_conflict = e.copy()
  with_conflict[0, 5] = with_conflict[5, 0] = with_conflict[1, 5] = 5
  np.testing.assert_allclose(_run(layers, h, with_conflict, mask, k), _run(layers, h, e, mask, k),
                             atol=1e-6)
  six = _layers(1, types=6)
  k6 = k and 3                            # node 1 has 3 neighbours with the CONFLICT edge read
  assert np.abs(_run(six, h, with_conflict, mask, k6) - _run(six, h, e, mask, k6))[[0, 5]].min() > 1e-3


def _random_graph(rng, b, num_l, degree, types=5):
  """edges [b, L, L] with exactly `degree` random out-neighbours per node, of random types."""
  e = np.zeros((b, num_l, num_l), np.int32)
  for i in range(b):
    for n in range(num_l):
      others = np.delete(np.arange(num_l), n)
      e[i, n, rng.choice(others, degree, replace=False)] = rng.integers(1, types, degree)
  return e


def test_neighbour_lists_hold_each_nodes_neighbours_in_order():
  rng = np.random.default_rng(6)
  e = _random_graph(rng, 2, L, 3)
  mask = np.ones((2, L), bool)
  mask[1, 2] = False
  index, types, valid = (np.asarray(x) for x in neighbour_lists(jnp.asarray(e), jnp.asarray(mask), 5, 4))
  for b in range(2):
    for n in range(L):
      if not mask[b, n]:
        assert not valid[b, n].any()
        continue
      want = [j for j in range(L) if e[b, n, j] > 0 and mask[b, j]]
      assert index[b, n, 0] == n and types[b, n, 0] == 0 and valid[b, n, 0]
      got = index[b, n, 1:][valid[b, n, 1:]]
      assert list(got) == want and list(types[b, n, 1:][valid[b, n, 1:]]) == list(e[b, n, want])


def test_both_layouts_have_the_same_values_and_gradients_over_a_batch():
  """Two layers on [2, 3, L, D] (two leading axes), 3 neighbours per node, lists of 3 and 5."""
  rng = np.random.default_rng(7)
  h = jnp.asarray(rng.normal(size=(2, 3, L, D)), jnp.float32)
  e = jnp.asarray(_random_graph(rng, 6, L, 3).reshape(2, 3, L, L))
  mask = jnp.asarray(rng.random((2, 3, L)) < 0.8)
  layers = _layers(2, seed=8)
  w = jnp.asarray(rng.normal(size=(D,)), jnp.float32)

  def loss(layers, h, k):
    return jnp.sum(jnp.tanh(graph_attention_stack(layers, h, e, mask, k)) * w)

  grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), static_argnums=2)
  ref = grad(layers, h, 0)
  for k in (3, 5):
    out = grad(layers, h, k)
    # float32, the same terms summed in another order: a few ulps of O(1) values
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref)):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_a_node_with_more_neighbours_than_the_lists_is_an_error():
  """The chain with node 0 also linked to 5 and 6: node 0 has 3 neighbours, every other <= 2."""
  rng = np.random.default_rng(9)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e = _chain()
  e[0, 5] = e[0, 6] = 3
  layers, mask = _layers(1), np.ones(L, bool)
  np.testing.assert_allclose(_run(layers, h, e, mask, 3), _run(layers, h, e, mask), atol=1e-5)
  with pytest.raises(Exception, match='3 neighbours, more than predictor.gat_neighbours = 2'):
    _run(layers, h, e, mask, 2)
  # a padded neighbour is not read, so it does not count
  mask[6] = False
  np.testing.assert_allclose(_run(layers, h, e, mask, 2), _run(layers, h, e, mask), atol=1e-5)
