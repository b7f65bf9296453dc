"""Multi-head graph attention over the directed lane graph, as a pure function of params.

For node i with neighbours j (edges[i, j] = t > 0, plus a self loop of type 0):
  z_t(j)  = W_t h_j                                   (one projection per edge type)
  e_ij    = LeakyReLU(a_dst . W_0 h_i + a_src_t . z_t(j))   per head
  alpha   = softmax_j(e_ij) over valid neighbours
  h'_i    = ELU(concat_heads(sum_j alpha_ij z_t(j))) + h_i    (residual), 0 for padded i
Padded nodes are neither neighbours nor outputs, so they never influence real nodes.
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


def graph_attention_stack(layers, h, edges, mask):
  """Applies layers (a list of param dicts) in turn; [..., L, D] -> [..., L, D]."""
  h = jnp.where(mask[..., None], h, 0.0)
  for p in layers:
    h = graph_attention(p, h, edges, mask)
  return h


class GraphAttention(nnx.Module):
  """nnx wrapper holding the params of a stack of `graph_attention` layers (batched input)."""

  def __init__(self, dim, num_heads, num_layers, *, rngs: nnx.Rngs,
               num_edge_types: int = NUM_EDGE_TYPES):
    keys = jax.random.split(rngs.params(), num_layers)
    self.layers = nnx.List([
        nnx.Dict({k: nnx.Param(v)
                  for k, v in init_gat_layer(kk, dim, num_heads, num_edge_types).items()})
        for kk in keys])

  def __call__(self, h, edges, mask):
    """h [B, L, D], edges [B, L, L], mask [B, L] -> [B, L, D]."""
    layers = [{k: v[...] for k, v in layer.items()} for layer in self.layers]
    return graph_attention_stack(layers, h, edges, mask)
