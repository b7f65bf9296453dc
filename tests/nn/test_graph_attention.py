import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.nn.graph_attention import graph_attention, graph_attention_stack, init_gat_layer

D, HEADS, L = 8, 2, 7


def _layers(n=2, seed=0, types=5):
  return [init_gat_layer(k, D, HEADS, types) for k in jax.random.split(jax.random.PRNGKey(seed), n)]


def _chain():
  """0 -> 1 -> 2 -> 3 -> 4 (successor, with predecessor back-edges); 5, 6 isolated."""
  e = np.zeros((L, L), np.int32)
  for i in range(4):
    e[i, i + 1], e[i + 1, i] = 1, 2
  return e


def _run(layers, h, e, mask):
  return np.asarray(graph_attention_stack(layers, jnp.asarray(h), jnp.asarray(e), jnp.asarray(mask)))


def test_unreachable_nodes_do_not_influence():
  rng = np.random.default_rng(0)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(2)
  base = _run(layers, h, e, mask)
  far = h.copy()
  far[3] += 5.0                       # 3 hops from node 0: outside 2 layers
  far[5] += 5.0                       # no path at all
  out = _run(layers, far, e, mask)
  np.testing.assert_allclose(out[0], base[0], atol=1e-6)
  near = h.copy()
  near[2] += 5.0                      # 2 hops: inside
  assert np.abs(_run(layers, near, e, mask)[0] - base[0]).max() > 1e-3


def test_permuting_nodes_permutes_outputs():
  rng = np.random.default_rng(1)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  mask[6] = False
  perm = rng.permutation(L)
  layers = _layers(2)
  base = _run(layers, h, e, mask)
  out = _run(layers, h[perm], e[np.ix_(perm, perm)], mask[perm])
  np.testing.assert_allclose(out, base[perm], rtol=1e-5, atol=1e-5)   # float32, sums reordered


def test_edge_types_matter_and_padding_is_inert():
  rng = np.random.default_rng(2)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(1)
  base = _run(layers, h, e, mask)
  swapped = np.where(e == 1, 2, np.where(e == 2, 1, e))
  assert np.abs(_run(layers, h, swapped, mask) - base)[:5].max() > 1e-3
  # a padded node connected to real ones changes nothing, whatever its features
  mask[4] = False
  pad = _run(layers, h, e, mask)
  h2 = h.copy()
  h2[4] = 1e3
  np.testing.assert_allclose(_run(layers, h2, e, mask), pad, atol=1e-6)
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
  for k in range(b):
    ref = _reference_layer(p, h[k].astype(np.float64), e[k], mask[k])
    one = np.asarray(graph_attention(p, jnp.asarray(h[k]), jnp.asarray(e[k]),
                                     jnp.asarray(mask[k])))
    # float32 against float64: products of O(1) terms summed over <= L neighbours
    np.testing.assert_allclose(batched[k], ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(one, ref, rtol=1e-4, atol=1e-4)
    assert np.all(batched[k][~mask[k]] == 0)


def test_an_edge_type_without_projections_is_dropped():
  """5-type params given a CONFLICT edge (type 5) act as if it were absent."""
  rng = np.random.default_rng(5)
  h = rng.normal(size=(L, D)).astype(np.float32)
  e, mask = _chain(), np.ones(L, bool)
  layers = _layers(1)
  with_conflict = e.copy()
  with_conflict[0, 5] = with_conflict[5, 0] = 5
  np.testing.assert_allclose(_run(layers, h, with_conflict, mask), _run(layers, h, e, mask),
                             atol=1e-6)
  six = _layers(1, types=6)
  assert np.abs(_run(six, h, with_conflict, mask) - _run(six, h, e, mask))[[0, 5]].min() > 1e-3
