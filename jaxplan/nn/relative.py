"""Relative-pose attention: the paper's graph encoder with every agent-agent and agent-lane key
seen from the querying agent's own pose (not in the paper; HiVT / QCNet-style relative encodings).

In the paper's encoder an agent's query and its keys (the other agents, the lane nodes) are each
embedded from their own EV-frame coordinates, so "the lane under me" or "the gap to my leader"
is a difference of two absolute positions that dot-product attention has to recover. Here the
key and value of j for query i are W (h_j + r_ij), r_ij an MLP of j's pose in i's frame at the
current step (position, heading difference, velocity; for a lane node its first, middle and last
points and its heading), so those quantities are inputs:

    encoder = 'graph_relative'        (predictor.encoder; ENCODERS in jaxplan/nn/encoders.py)

Everything else (motion LSTM, lane MLP and graph attention, crosswalks, scene fusion) is the
paper's `SceneEncoder`; masks as there: padded agents and lanes are never keys, and a query with
no valid key gets a zero attention output.

Two orderings of the interaction (not in the paper; `InteractionEncoder`):

    encoder = 'relative_map_first'    the agent-lane attention first, so that agent-agent
                                      attention acts on map-aware agents (HiVT / QCNet order):
                                      in the paper's order "j is on a lane that crosses mine"
                                      is invisible to i's agent-agent attention
    encoder = 'relative_occupancy'    that, and before it each lane node attends to the agents
                                      (the same relative pairs, seen from the node), so a lane
                                      an agent queries carries who is on it or coming
"""
import jax
import jax.numpy as jnp
from flax import nnx

from jaxplan.geometry import rotate_into
from jaxplan.nn.encoders import MLP, SceneEncoder
from jaxplan.nn.graph_attention import NUM_EDGE_TYPES

POSITION_SCALE = 20.0     # m: relative positions enter the MLPs divided by this
SPEED_SCALE = 10.0        # m/s: relative velocities likewise


def agent_pair_features(current):
  """current [B, A, 5] (x, y, heading, vx, vy; EV frame) -> [B, A(i), A(j), 7]: j's position
  and velocity in i's frame (scaled), cos / sin of its heading relative to i's."""
  pos, head, vel = current[..., :2], current[..., 2], current[..., 3:5]
  hi = head[:, :, None]
  dp = rotate_into(pos[:, None, :, :] - pos[:, :, None, :], hi) / POSITION_SCALE
  dv = rotate_into(jnp.broadcast_to(vel[:, None], dp.shape), hi) / SPEED_SCALE
  dh = head[:, None, :] - hi
  return jnp.concatenate([dp, jnp.cos(dh)[..., None], jnp.sin(dh)[..., None], dv,
                          jnp.linalg.norm(dp, axis=-1, keepdims=True)], -1)


def lane_pair_features(current, lanes):
  """current [B, A, 5], lanes [B, L, P, 5] -> [B, A, L, 8]: the node's first, middle and last
  points in each agent's frame (scaled) and cos / sin of its middle heading relative to it."""
  p = lanes.shape[2]
  pts = lanes[:, :, jnp.array([0, p // 2, p - 1]), :2]                 # [B, L, 3, 2]
  pos, head = current[..., :2], current[..., 2]
  d = pts[:, None] - pos[:, :, None, None]                              # [B, A, L, 3, 2]
  d = rotate_into(d, head[:, :, None, None]) / POSITION_SCALE
  dh = lanes[:, None, :, p // 2, 2] - head[:, :, None]                  # [B, A, L]
  b, a, l = dh.shape
  return jnp.concatenate([d.reshape(b, a, l, 6), jnp.cos(dh)[..., None], jnp.sin(dh)[..., None]],
                         -1)


class RelativeAttention(nnx.Module):
  """Multi-head attention whose keys and values carry the relative pose of each key to each
  query: __call__(x [B, Q, D], kv [B, K, D], rel_hidden [B, Q, K, E], rel_out, mask [B, Q, K])
  -> [B, Q, D], with r_ij = rel_out(rel_hidden_ij) [D] added to kv_j before W_k and W_v."""

  def __init__(self, dim, heads, *, rngs: nnx.Rngs):
    if dim % heads:
      raise ValueError(f'relative attention: dim {dim} not divisible by heads {heads}')
    self.heads = heads
    self.q = nnx.Linear(dim, dim, rngs=rngs)
    self.k = nnx.Linear(dim, dim, rngs=rngs)
    self.v = nnx.Linear(dim, dim, rngs=rngs)
    self.o = nnx.Linear(dim, dim, rngs=rngs)

  def __call__(self, x, kv, rel_hidden, rel_out: nnx.Linear, mask):
    """rel_hidden [B, Q, K, E]: the relative-pose MLP's last hidden layer, rel_out its output
    layer (E -> D), so that r_ij = rel_out(rel_hidden_ij) = rel_hidden_ij W_r + b_r.

    The key of j for query i is W_k (kv_j + r_ij) = k_j + rel_hidden_ij A_k + c_k with
    A_k = W_r W_k [E, D], c_k = b_r W_k; values likewise. Per head h the pair terms are moved
    to the query side, so no [B, Q, K, D] key or value is ever formed:
      q_ih . key_ijh = q_ih . k_jh + (A_kh q_ih) . rel_hidden_ij + q_ih . c_kh
      sum_j w_ijh value_ijh = sum_j w_ijh v_jh + (sum_j w_ijh rel_hidden_ij) A_vh + c_vh sum_j w_ijh
    (q_ih . c_kh is the same for every j: the softmax does not see it). The same function and
    parameters as adding r_ij before W_k and W_v, with [B, Q, H, K] x E products over the pairs
    instead of [B, Q, K] x E x 2D ones (the pairs are the encoder's largest tensor)."""
    b, q_len, d = x.shape
    h = self.heads
    dh = d // h
    w_out, b_out = rel_out.kernel[...], rel_out.bias[...]
    e = w_out.shape[0]
    a_k = (w_out @ self.k.kernel[...]).reshape(e, h, dh)                       # [E, H, D/H]
    a_v = (w_out @ self.v.kernel[...]).reshape(e, h, dh)
    c_v = (b_out @ self.v.kernel[...]).reshape(h, dh)
    q = self.q(x).reshape(b, q_len, h, dh)
    k = self.k(kv).reshape(b, -1, h, dh)                                     # [B, K, H, D/H]
    v = self.v(kv).reshape(b, -1, h, dh)
    u = jnp.einsum('bqhe,fhe->bqhf', q, a_k)                                  # [B, Q, H, E]
    logits = (jnp.einsum('bqhe,bkhe->bqhk', q, k)
              + jnp.einsum('bqhf,bqkf->bqhk', u, rel_hidden)) / jnp.sqrt(d / h)
    logits = jnp.where(mask[:, :, None], logits, -1e30)
    w = jax.nn.softmax(logits, -1) * mask[:, :, None]                         # [B, Q, H, K]
    pooled = jnp.einsum('bqhk,bqkf->bqhf', w, rel_hidden)                     # [B, Q, H, E]
    out = (jnp.einsum('bqhk,bkhe->bqhe', w, v) + jnp.einsum('bqhf,fhe->bqhe', pooled, a_v)
           + jnp.sum(w, -1)[..., None] * c_v)
    out = self.o(out.reshape(b, q_len, d))
    return jnp.where(jnp.any(mask, -1)[..., None], out, 0.0)


class RelativeBlock(nnx.Module):
  """Post-norm block as encoders.AttentionBlock, with RelativeAttention."""

  def __init__(self, dim, heads, *, rngs: nnx.Rngs):
    self.att = RelativeAttention(dim, heads, rngs=rngs)
    self.ln1 = nnx.LayerNorm(dim, rngs=rngs)
    self.ff = MLP([dim, 2 * dim, dim], rngs=rngs)
    self.ln2 = nnx.LayerNorm(dim, rngs=rngs)

  def __call__(self, x, kv, rel_hidden, rel_out, mask, x_mask):
    x = self.ln1(x + self.att(x, kv, rel_hidden, rel_out, mask))
    x = self.ln2(x + self.ff(x))
    return jnp.where(x_mask[..., None], x, 0.0)


class RelativeSceneEncoder(SceneEncoder):
  """SceneEncoder with relative-pose agent-agent and agent-lane attention. Same interface:
  __call__(batch) -> (O [B, A, H, D], agent_mask [B, A])."""

  def __init__(self, dim, heads, gat_layers, *, rngs: nnx.Rngs, input_scale=(1.0, 1.0),
               edge_types=NUM_EDGE_TYPES):
    super().__init__(dim, heads, gat_layers, rngs=rngs, input_scale=input_scale,
                     edge_types=edge_types)
    del self.a2a, self.a2l                # replaced by their relative versions below
    self.agent_rel = MLP([7, dim, dim], rngs=rngs)
    self.lane_rel = MLP([8, dim, dim], rngs=rngs)
    self.rel_a2a = nnx.List([RelativeBlock(dim, heads, rngs=rngs) for _ in range(2)])
    self.rel_a2l = RelativeAttention(dim, heads, rngs=rngs)

  def _inputs(self, batch):
    """(motion [B, A, H, D], agent_mask [B, A], last [B, A, D], current agent states
    [B, A, F] (zero where padded), lanes [B, L, D], lane-pair features [B, A, L, 8], lane
    mask [B, A, L])."""
    motion, agent_mask = self._motion(batch)
    current = jnp.where(agent_mask[..., None], batch.agents[:, :, -1], 0.0)
    lane_mask = agent_mask[:, :, None] & batch.lanes_valid[:, None, :]
    return (motion, agent_mask, motion[:, :, -1], current, self.lanes(batch),
            lane_pair_features(current, batch.lanes), lane_mask)

  def _agent_lane(self, last, lanes, pairs, lane_mask, agent_mask):
    """Relative agent-lane attention [B, A, D], zero at padded agents."""
    a2l = self.rel_a2l(last, lanes, self.lane_rel.hidden(pairs), self.lane_rel.layers[-1],
                       lane_mask)
    return jnp.where(agent_mask[..., None], a2l, 0.0)

  def _agent_agent(self, x, current, agent_mask):
    """The relative agent-agent blocks on x [B, A, D]."""
    pair_mask = agent_mask[:, :, None] & agent_mask[:, None, :]          # [B, A, A]
    rel = self.agent_rel.hidden(agent_pair_features(current))
    for blk in self.rel_a2a:
      x = blk(x, x, rel, self.agent_rel.layers[-1], pair_mask, agent_mask)
    return x

  def __call__(self, batch):
    motion, agent_mask, last, current, lanes, pairs, lane_mask = self._inputs(batch)
    a2l = self._agent_lane(last, lanes, pairs, lane_mask, agent_mask)
    x = self._agent_agent(last, current, agent_mask)
    return self._fuse(batch, motion, agent_mask, last, x, a2l, lanes, batch.lanes_valid)


class InteractionEncoder(RelativeSceneEncoder):
  """RelativeSceneEncoder with the agent-lane attention before the agent-agent one
  ('relative_map_first'), optionally after a lane-agent attention (`lane_occupancy`,
  'relative_occupancy'). Same interface: __call__(batch) -> (O [B, A, H, D], agent_mask [B, A])."""
  lane_occupancy = False

  def __init__(self, dim, heads, gat_layers, *, rngs: nnx.Rngs, input_scale=(1.0, 1.0),
               edge_types=NUM_EDGE_TYPES):
    super().__init__(dim, heads, gat_layers, rngs=rngs, input_scale=input_scale,
                     edge_types=edge_types)
    self.map_ln = nnx.LayerNorm(dim, rngs=rngs)
    if self.lane_occupancy:
      self.occupancy_rel = MLP([8, dim, dim], rngs=rngs)
      self.occupancy = RelativeBlock(dim, heads, rngs=rngs)

  def __call__(self, batch):
    motion, agent_mask, last, current, lanes, pairs, lane_mask = self._inputs(batch)
    if self.lane_occupancy:                      # lanes <- agents: the same pairs, [B, L, A]
      lanes = self.occupancy(lanes, last, self.occupancy_rel.hidden(jnp.swapaxes(pairs, 1, 2)),
                             self.occupancy_rel.layers[-1], jnp.swapaxes(lane_mask, 1, 2),
                             batch.lanes_valid)
    a2l = self._agent_lane(last, lanes, pairs, lane_mask, agent_mask)
    x = jnp.where(agent_mask[..., None], self.map_ln(last + a2l), 0.0)  # map-aware agents
    x = self._agent_agent(x, current, agent_mask)
    return self._fuse(batch, motion, agent_mask, last, x, a2l, lanes, batch.lanes_valid)


class OccupancyEncoder(InteractionEncoder):
  """InteractionEncoder whose lane nodes first attend to the agents ('relative_occupancy')."""
  lane_occupancy = True
