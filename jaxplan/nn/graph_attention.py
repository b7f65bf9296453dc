"""Multi-head graph attention over the directed lane graph, as a pure function of params.

For node i with neighbours j (edges[i, j] = t > 0, plus a self loop of type 0):
  z_t(j)  = W_t h_j                                   (one projection per edge type)
  e_ij    = LeakyReLU(a_dst . W_0 h_i + a_src_t . z_t(j))   per head
  alpha   = softmax_j(e_ij) over valid neighbours
  h'_i    = ELU(concat_heads(sum_j alpha_ij z_t(j))) + h_i    (residual), 0 for padded i
Padded nodes are neither neighbours nor outputs, so they never influence real nodes.

Two layouts of the same function (`max_neighbours`, predictor.gat_neighbours): 0 dense over all
(i, j) pairs, exact for any graph; K > 0 over each node's self loop and its first K neighbours,
gathered once for all layers, about half the time of a training step's graph attention on CPU
where K is the lane graph's degree (bench/results/train_compare.md). A node with more than K
neighbours is an error at run time (`check_degree`), never a silently dropped edge.
"""
import jax
import jax.numpy as jnp
from flax import nnx

NUM_EDGE_TYPES = 5   # 0 self, 1 successor, 2 predecessor, 3 left, 4 right (+ 5 conflict: 6 types)


def init_gat_layer(key, dim, num_heads, num_edge_types: int = NUM_EDGE_TYPES):
  """Params of one layer: w [E, D, D], a_src [E, heads, D/heads], a_dst [heads, D/heads] for E
  edge types (the self loop's 0 included; jaxplan/data/lane_graph.py: 5, or 6 with its CONFLICT
  edges). An edge of a type >= E in the input is ignored (it gets no projection)."""
  if dim % num_heads:
    raise ValueError(f'graph attention: dim {dim} not divisible by num_heads {num_heads}')
  k1, k2, k3 = jax.random.split(key, 3)
  dh = dim // num_heads
  return dict(w=jax.random.normal(k1, (num_edge_types, dim, dim)) / jnp.sqrt(dim),
              a_src=jax.random.normal(k2, (num_edge_types, num_heads, dh)) * 0.1,
              a_dst=jax.random.normal(k3, (num_heads, dh)) * 0.1)


def graph_attention(params, h, edges, mask):
  """One GAT layer. h [..., L, D], edges [..., L, L] int, mask [..., L] bool -> [..., L, D]
  (any leading batch axes, or none).

  Dense over (i, j), the type of each edge selected by a mask rather than a gather: the
  aggregation is one contraction over (type, neighbour) per head. The gather of z_t(j) by
  type_ij it replaces (and its scatter-add in the backward pass) was the largest cost of a
  training step on CPU: without it configs/synthetic.py's step takes 0.73-0.76x as long, with
  jaxplan/nn/relative.py's merged projections (bench/results/train_compare.md). Same function.
  """
  lead, (num_l, dim) = h.shape[:-2], h.shape[-2:]
  h, edges, mask = (x.reshape((-1,) + x.shape[len(lead):]) for x in (h, edges, mask))
  b = h.shape[0]
  heads, dh = params['a_dst'].shape
  n_types = params['w'].shape[0]
  z = jnp.einsum('bld,tde->btle', h, params['w']).reshape(b, n_types, num_l, heads, dh)
  eye = jnp.eye(num_l, dtype=bool)
  types = jnp.where(eye, 0, edges)                                         # [B, L(i), L(j)]
  adj = (((edges > 0) & (edges < n_types)) | eye) & mask[:, :, None] & mask[:, None, :]
  onehot = types[:, None] == jnp.arange(n_types)[None, :, None, None]   # [B, E, L, L]
  src = jnp.einsum('btjhd,thd->bthj', z, params['a_src'])                  # [B, E, heads, L]
  dst = jnp.einsum('bihd,hd->bhi', z[:, 0], params['a_dst'])               # [B, heads, L]
  # score of neighbour j under the type of edge (i, j): [B, heads, L(i), L(j)]
  src_ij = jnp.sum(jnp.where(onehot[:, :, None], src[:, :, :, None, :], 0.0), 1)
  logits = jax.nn.leaky_relu(dst[..., None] + src_ij, 0.2)
  logits = jnp.where(adj[:, None], logits, -1e30)
  alpha = jax.nn.softmax(logits, axis=-1) * adj[:, None]
  alpha_t = jnp.where(onehot[:, :, None], alpha[:, None], 0.0)             # [B, E, heads, L, L]
  out = jnp.einsum('bthij,btjhd->bihd', alpha_t, z).reshape(b, num_l, dim)
  out = jax.nn.elu(out) + h
  out = jnp.where(mask[..., None], out, 0.0)
  return out.reshape(lead + (num_l, dim))


def _adjacency(edges, mask, n_types):
  """[B, L, L] bool: i -> j is an edge of a type with projections (1 .. n_types - 1) between
  valid nodes, the self loop left out."""
  eye = jnp.eye(edges.shape[-1], dtype=bool)
  return ((edges > 0) & (edges < n_types) & ~eye) & mask[:, :, None] & mask[:, None, :]


def _raise_if_over(degree, max_neighbours):
  if int(degree) > max_neighbours:
    raise ValueError(f'graph attention: a lane node has {int(degree)} neighbours, more than '
                     f'predictor.gat_neighbours = {max_neighbours}; raise it to at least '
                     f'{int(degree)}, or set it to 0 (dense: any degree)')


def check_degree(edges, mask, n_types, max_neighbours):
  """Raises (at run time, from inside jit too) where a valid node of edges [..., L, L] has more
  than max_neighbours neighbours by edges of the types 1 .. n_types - 1."""
  degree = jnp.max(jnp.sum(_adjacency(edges, mask, n_types), -1), initial=0)
  jax.debug.callback(_raise_if_over, degree, max_neighbours)


def neighbour_lists(edges, mask, n_types, max_neighbours):
  """The sparse layout's neighbours of each node, edges [B, L, L], mask [B, L] ->
  (index, type, valid), each [B, L, 1 + K]: slot 0 the self loop (type 0, valid where the node
  is), then the node's neighbours in index order, padded with invalid slots. Built by ranking
  with a cumulative sum, not a sort (a top-k took longer than the attention it feeds)."""
  num_l = edges.shape[-1]
  adj = _adjacency(edges, mask, n_types)
  rank = jnp.cumsum(adj, -1, dtype=jnp.int32) - 1                          # [B, L(i), L(j)]
  slot = adj[:, :, None] & (rank[:, :, None] == jnp.arange(max_neighbours)[:, None])
  index = jnp.sum(jnp.where(slot, jnp.arange(num_l), 0), -1)              # [B, L, K]
  types = jnp.sum(jnp.where(slot, edges[:, :, None], 0), -1)
  own = jnp.broadcast_to(jnp.arange(num_l)[:, None], index.shape[:2] + (1,))
  return (jnp.concatenate([own, index], -1), jnp.concatenate([jnp.zeros_like(own), types], -1),
          jnp.concatenate([mask[:, :, None], jnp.any(slot, -1)], -1))


def sparse_graph_attention(params, h, neighbours, mask):
  """`graph_attention` over neighbour lists: h [B, L, D], neighbours = `neighbour_lists(...)`,
  mask [B, L] -> [B, L, D]. The same function as the dense layout where no node has more
  neighbours than the lists hold; z_t(j) is gathered by (type, j) from the E projections of
  every node."""
  index, types, valid = neighbours
  b, num_l, dim = h.shape
  heads, dh = params['a_dst'].shape
  n_types = params['w'].shape[0]
  k = index.shape[-1]
  z = jnp.einsum('bld,tde->btle', h, params['w']).reshape(b, n_types, num_l, heads, dh)
  src = jnp.einsum('btlhd,thd->btlh', z, params['a_src']).reshape(b, n_types * num_l, heads)
  dst = jnp.einsum('bihd,hd->bih', z[:, 0], params['a_dst'])                 # [B, L, heads]
  flat = (types * num_l + index).reshape(b, num_l * k)                       # row of z_t(j)
  z_nb = jnp.take_along_axis(z.reshape(b, n_types * num_l, heads, dh), flat[:, :, None, None], 1)
  src_nb = jnp.take_along_axis(src, flat[:, :, None], 1).reshape(b, num_l, k, heads)
  logits = jax.nn.leaky_relu(dst[:, :, None] + src_nb, 0.2)
  logits = jnp.where(valid[..., None], logits, -1e30)
  alpha = jax.nn.softmax(logits, axis=2) * valid[..., None]                 # [B, L, K, heads]
  out = jnp.einsum('bikh,bikhd->bihd', alpha, z_nb.reshape(b, num_l, k, heads, dh))
  out = jax.nn.elu(out.reshape(b, num_l, dim)) + h
  return jnp.where(mask[..., None], out, 0.0)


def graph_attention_stack(layers, h, edges, mask, max_neighbours: int = 0):
  """Applies layers (a list of param dicts) in turn; [..., L, D] -> [..., L, D].
  max_neighbours: 0 the dense layout, K > 0 neighbour lists of K (an error where a node has
  more: `check_degree`); the same function either way."""
  h = jnp.where(mask[..., None], h, 0.0)
  if not layers:
    return h
  if max_neighbours <= 0:
    for p in layers:
      h = graph_attention(p, h, edges, mask)
    return h
  lead, (num_l, dim) = h.shape[:-2], h.shape[-2:]
  h, edges, mask = (x.reshape((-1,) + x.shape[len(lead):]) for x in (h, edges, mask))
  n_types = layers[0]['w'].shape[0]
  check_degree(edges, mask, n_types, max_neighbours)
  neighbours = neighbour_lists(edges, mask, n_types, max_neighbours)
  for p in layers:
    h = sparse_graph_attention(p, h, neighbours, mask)
  return h.reshape(lead + (num_l, dim))


class GraphAttention(nnx.Module):
  """nnx wrapper holding the params of a stack of `graph_attention` layers (batched input)."""

  def __init__(self, dim, num_heads, num_layers, *, rngs: nnx.Rngs,
               num_edge_types: int = NUM_EDGE_TYPES, max_neighbours: int = 0):
    self.max_neighbours = int(max_neighbours)    # graph_attention_stack's layout (static)
    keys = jax.random.split(rngs.params(), num_layers)
    self.layers = nnx.List([
        nnx.Dict({k: nnx.Param(v)
                  for k, v in init_gat_layer(kk, dim, num_heads, num_edge_types).items()})
        for kk in keys])

  def __call__(self, h, edges, mask):
    """h [B, L, D], edges [B, L, L], mask [B, L] -> [B, L, D]."""
    layers = [{k: v[...] for k, v in layer.items()} for layer in self.layers]
    return graph_attention_stack(layers, h, edges, mask, self.max_neighbours)
