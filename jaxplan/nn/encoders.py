"""Scene encoders: Batch -> observation embedding O_t [B, A, H, D] and its masks.

SceneEncoder (the paper's): per-agent LSTM over the history (type embedded; motion features keep
the time axis), lane-node MLP + graph attention over the directed lane graph, crosswalk MLP,
agent-agent self-attention (2 layers) on the last step, agent-lane and agent-crosswalk
cross-attention (query = last motion feature), then agent-scene cross-attention; the interaction
feature is broadcast over time and concatenated with the motion features.

VectorMapEncoder (DIPP-style ablation): the same, but each agent attends over its own 6 local
lanes (per-point MLP + max-pool) instead of the shared lane graph.

RelativeSceneEncoder ('graph_relative', jaxplan/nn/relative.py; not in the paper): SceneEncoder
with the agent-agent and agent-lane keys seen from the querying agent's own pose;
'relative_map_first' and 'relative_occupancy' (the same module) reorder its interaction.

Masking: padded agents, lanes and crosswalks are zeroed before and after every block, are never
attention keys, and an agent with no valid key gets a zero attention output, so changing padding
never changes a real output.
"""
import jax
import jax.numpy as jnp
from flax import nnx

from jaxplan.nn.graph_attention import NUM_EDGE_TYPES, GraphAttention


class MLP(nnx.Module):
  def __init__(self, sizes, *, rngs: nnx.Rngs, final_act=False):
    self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:])])
    self.final_act = final_act

  def __call__(self, x):
    x = self.layers[-1](self.hidden(x))
    return jax.nn.relu(x) if self.final_act else x

  def hidden(self, x):
    """The activations entering the last layer."""
    for layer in self.layers[:-1]:
      x = jax.nn.relu(layer(x))
    return x


def masked_attention(mha, query, keys, key_mask, query_mask=None):
  """Cross-attention [B, Q, D] x [B, K, D] honouring key_mask [B, K] (or per query [B, Q, K]);
  zero where a query has no valid key or is itself padded."""
  if key_mask.ndim == 3:                                               # per-query keys
    mask = key_mask[:, None]                                           # [B, 1, Q, K]
    keys = jnp.where(jnp.any(key_mask, 1)[..., None], keys, 0.0)
    has_key = jnp.any(key_mask, -1)[..., None]                         # [B, Q, 1]
  else:
    mask = key_mask[:, None, None, :]                                  # [B, 1, 1, K]
    keys = jnp.where(key_mask[..., None], keys, 0.0)
    has_key = jnp.any(key_mask, -1)[:, None, None]
  out = mha(query, keys, mask=mask, decode=False)
  out = jnp.where(has_key, out, 0.0)
  if query_mask is not None:
    out = jnp.where(query_mask[..., None], out, 0.0)
  return out


class AttentionBlock(nnx.Module):
  """Post-norm transformer block: x + MHA(x, kv) -> LN -> x + FF -> LN."""

  def __init__(self, dim, heads, *, rngs: nnx.Rngs):
    self.mha = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)
    self.ln1 = nnx.LayerNorm(dim, rngs=rngs)
    self.ff = MLP([dim, 2 * dim, dim], rngs=rngs)
    self.ln2 = nnx.LayerNorm(dim, rngs=rngs)

  def __call__(self, x, kv, kv_mask, x_mask):
    x = self.ln1(x + masked_attention(self.mha, x, kv, kv_mask, x_mask))
    x = self.ln2(x + self.ff(x))
    return jnp.where(x_mask[..., None], x, 0.0)


def motion_inputs(batch, position_scale: float = 1.0, speed_scale: float = 1.0):
  """[B, A, H, 9]: x / position_scale, y / position_scale, cos h, sin h, vx / speed_scale,
  vy / speed_scale, length, width, valid (zero where invalid)."""
  a = batch.agents
  v = batch.agents_valid[..., None].astype(a.dtype)
  size = jnp.broadcast_to(batch.agents_size[:, :, None, :], a.shape[:3] + (2,))
  feats = jnp.concatenate([a[..., :2] / position_scale, jnp.cos(a[..., 2:3]),
                           jnp.sin(a[..., 2:3]), a[..., 3:5] / speed_scale, size, v], -1)
  return feats * v


def map_inputs(points, position_scale: float = 1.0, speed_scale: float = 1.0):
  """Map points [..., F] (x, y, then for lanes heading and speed limit, then anything) with
  x, y divided by position_scale and the speed limit (F >= 4) by speed_scale."""
  xy = points[..., :2] / position_scale
  if points.shape[-1] < 4:
    return jnp.concatenate([xy, points[..., 2:]], -1)
  return jnp.concatenate([xy, points[..., 2:3], points[..., 3:4] / speed_scale, points[..., 4:]],
                         -1)


class _Common(nnx.Module):
  """Motion LSTM, agent-agent attention, crosswalk encoder, scene fusion (shared parts)."""

  def _init_common(self, dim, heads, rngs, input_scale=(1.0, 1.0)):
    # (m, m/s) positions and velocities (agents, lanes, crosswalks) are divided by before
    # their first layer (predictor.input_scale; (1, 1): raw metres, the paper)
    self.position_scale, self.speed_scale = (float(x) for x in input_scale)
    self.motion_in = nnx.Linear(9, dim, rngs=rngs)
    self.type_embed = nnx.Embed(4, dim, rngs=rngs)
    self.lstm = nnx.RNN(nnx.LSTMCell(dim, dim, rngs=rngs), rngs=False)
    self.a2a = nnx.List([AttentionBlock(dim, heads, rngs=rngs) for _ in range(2)])
    self.cw_mlp = MLP([2, dim, dim], rngs=rngs)
    self.a2c = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)
    self.fuse = nnx.Linear(3 * dim, dim, rngs=rngs)
    self.a2s = AttentionBlock(dim, heads, rngs=rngs)
    self.out = nnx.Linear(2 * dim, dim, rngs=rngs)

  def _motion(self, batch):
    b, a, h, _ = batch.agents.shape
    x = (self.motion_in(motion_inputs(batch, self.position_scale, self.speed_scale))
         + self.type_embed(batch.agents_type)[:, :, None])
    x = x * batch.agents_valid[..., None]
    d = x.shape[-1]
    zeros = jnp.zeros((b * a, d), x.dtype)
    seq = self.lstm(x.reshape(b * a, h, d), initial_carry=(zeros, zeros)).reshape(b, a, h, d)
    agent_mask = batch.agents_valid[:, :, -1]
    return jnp.where(batch.agents_valid[..., None], seq, 0.0), agent_mask

  def _crosswalks(self, batch):
    cw = self.cw_mlp(self._map(batch.crosswalks))                       # [B, C, Pc, D]
    cw = jnp.max(cw, axis=2)
    return jnp.where(batch.crosswalks_valid[..., None], cw, 0.0)

  def _map(self, points):
    return map_inputs(points, self.position_scale, self.speed_scale)

  def _finish(self, batch, motion, agent_mask, last, lane_feat, lane_tokens, lane_mask):
    x = last
    for blk in self.a2a:
      x = blk(x, x, agent_mask, agent_mask)
    return self._fuse(batch, motion, agent_mask, last, x, lane_feat, lane_tokens, lane_mask)

  def _fuse(self, batch, motion, agent_mask, last, x, lane_feat, lane_tokens, lane_mask):
    """After agent-agent attention (x [B, A, D]): crosswalks, fusion, agent-scene attention,
    broadcast over the history. -> (O [B, A, H, D], agent_mask)."""
    cw = self._crosswalks(batch)
    a2c = masked_attention(self.a2c, last, cw, batch.crosswalks_valid, agent_mask)
    inter = self.fuse(jnp.concatenate([x, lane_feat, a2c], -1))
    scene = jnp.concatenate([x, lane_tokens, cw], 1)
    scene_mask = jnp.concatenate([agent_mask, lane_mask, batch.crosswalks_valid], 1)
    inter = self.a2s(inter, scene, scene_mask, agent_mask)               # [B, A, D]
    h = motion.shape[2]
    o = self.out(jnp.concatenate([motion, jnp.broadcast_to(inter[:, :, None], motion.shape)], -1))
    o = jnp.where(batch.agents_valid[..., None], o, 0.0)
    return o, agent_mask


class SceneEncoder(_Common):
  """The directed-lane-graph encoder. __call__(batch) -> (O [B, A, H, D], agent_mask [B, A])."""

  def __init__(self, dim, heads, gat_layers, *, rngs: nnx.Rngs, input_scale=(1.0, 1.0),
               edge_types=NUM_EDGE_TYPES):
    self._init_common(dim, heads, rngs, input_scale)
    self.lane_mlp = MLP([5, dim, dim], rngs=rngs)
    self.gat = GraphAttention(dim, heads, gat_layers, rngs=rngs, num_edge_types=edge_types)
    self.a2l = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)

  def lanes(self, batch):
    """Lane-node features [B, L, D] after graph attention."""
    pts = self.lane_mlp(self._map(batch.lanes))                         # [B, L, P, D]
    nodes = jnp.where(batch.lanes_valid[..., None], jnp.max(pts, axis=2), 0.0)
    return self.gat(nodes, batch.lane_edges, batch.lanes_valid)

  def __call__(self, batch):
    motion, agent_mask = self._motion(batch)
    last = motion[:, :, -1]
    lanes = self.lanes(batch)
    a2l = masked_attention(self.a2l, last, lanes, batch.lanes_valid, agent_mask)
    return self._finish(batch, motion, agent_mask, last, a2l, lanes, batch.lanes_valid)


class VectorMapEncoder(_Common):
  """DIPP-style per-agent local map encoder, same interface as SceneEncoder."""

  def __init__(self, dim, heads, gat_layers=0, *, rngs: nnx.Rngs, input_scale=(1.0, 1.0)):
    del gat_layers
    self._init_common(dim, heads, rngs, input_scale)
    self.local_mlp = MLP([4, dim, dim], rngs=rngs)
    self.a2l = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)

  def __call__(self, batch):
    motion, agent_mask = self._motion(batch)
    last = motion[:, :, -1]
    b, a = agent_mask.shape
    loc = jnp.max(self.local_mlp(self._map(batch.local_lanes)), axis=3)  # [B, A, 6, D]
    loc_mask = batch.local_lanes_valid & agent_mask[..., None]
    loc = jnp.where(loc_mask[..., None], loc, 0.0)
    q = last.reshape(b * a, 1, -1)
    a2l = masked_attention(self.a2l, q, loc.reshape(b * a, loc.shape[2], -1),
                           loc_mask.reshape(b * a, -1)).reshape(b, a, -1)
    a2l = jnp.where(agent_mask[..., None], a2l, 0.0)
    tokens = jnp.max(jnp.where(loc_mask[..., None], loc, -1e9), axis=2)   # one map token per agent
    tokens = jnp.where(jnp.any(loc_mask, -1)[..., None], tokens, 0.0)
    return self._finish(batch, motion, agent_mask, last, a2l, tokens, jnp.any(loc_mask, -1))


ENCODERS = {'graph': SceneEncoder, 'vector': VectorMapEncoder}


def register_encoder(name: str, cls) -> None:
  """Adds a scene encoder under `name` (then `predictor.encoder = name` in a config picks it);
  refuses duplicates. cls(dim, heads, gat_layers, *, rngs) is an nnx.Module whose
  __call__(batch) returns (O [B, A, H, D], agent_mask [B, A]), like SceneEncoder. It gets the
  keyword input_scale (m, m/s: what positions and velocities are divided by) only where
  predictor.input_scale is not (1, 1), and edge_types (the lane graph's edge types, self loop
  included) only where predictor.lane_edge_types is not 5."""
  if name in ENCODERS:
    raise KeyError(f'encoder {name!r} already registered; known: {sorted(ENCODERS)}')
  ENCODERS[name] = cls


# the relative-pose variant of SceneEncoder lives in its own module (it subclasses SceneEncoder)
from jaxplan.nn.relative import (InteractionEncoder, OccupancyEncoder,  # noqa: E402
                                 RelativeSceneEncoder)
register_encoder('graph_relative', RelativeSceneEncoder)
register_encoder('relative_map_first', InteractionEncoder)
register_encoder('relative_occupancy', OccupancyEncoder)
