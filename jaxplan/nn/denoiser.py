"""The minGPT-style transformer denoiser (as Diffusion Policy's TransformerForDiffusion).

Tokenisation: one token per future step holding the joint action of all A agents
(A x 5 = (dx, dy, dtheta, dvx, dvy) per agent), so the sequence is T tokens long whatever A is,
and joint structure between agents is modelled inside each token. The diffusion step k enters
as a sinusoidal embedding turned into a token prepended to the sequence; self-attention over
[k, a_1..a_T] is causal. The conditioning memory is O_t flattened over (agent, time) [A * H, D]
with learned agent and time position embeddings, attended by cross-attention. Output: the clean
sample x0 for every token. Padded agents' inputs are zeroed, so their noise cannot leak.
"""
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxplan.nn.encoders import MLP


def sinusoidal_embedding(k, dim):
  """[B] -> [B, dim]: cat(sin(k f), cos(k f)), f = exp(-log(1e4) i / (dim/2 - 1))."""
  half = dim // 2
  f = jnp.exp(-np.log(10000.0) * jnp.arange(half) / max(half - 1, 1))
  arg = k.astype(jnp.float32)[:, None] * f[None]
  return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], -1)


class DecoderBlock(nnx.Module):
  """Pre-norm: x += causal SelfAttn(LN x); x += CrossAttn(LN x, memory); x += FF(LN x)."""

  def __init__(self, dim, heads, *, rngs: nnx.Rngs):
    self.ln1, self.ln2, self.ln3 = (nnx.LayerNorm(dim, rngs=rngs) for _ in range(3))
    self.self_attn = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)
    self.cross_attn = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False, keep_rngs=False)
    self.ff = MLP([dim, 4 * dim, dim], rngs=rngs)

  def __call__(self, x, memory, memory_mask, causal):
    x = x + self.self_attn(self.ln1(x), mask=causal, decode=False)
    cross = self.cross_attn(self.ln2(x), memory, mask=memory_mask[:, None, None, :], decode=False)
    x = x + jnp.where(jnp.any(memory_mask, -1)[:, None, None], cross, 0.0)
    return x + self.ff(self.ln3(x))


class Denoiser(nnx.Module):
  def __init__(self, num_agents, horizon, history, dim, heads, layers, *, rngs: nnx.Rngs):
    self.num_agents, self.horizon, self.dim = num_agents, horizon, dim
    self.in_proj = nnx.Linear(num_agents * 5, dim, rngs=rngs)
    self.k_mlp = MLP([dim, 2 * dim, dim], rngs=rngs)
    init = nnx.initializers.normal(0.02)
    self.pos = nnx.Param(init(rngs.params(), (horizon + 1, dim)))
    self.agent_pos = nnx.Param(init(rngs.params(), (num_agents, dim)))
    self.time_pos = nnx.Param(init(rngs.params(), (history, dim)))
    self.blocks = nnx.List([DecoderBlock(dim, heads, rngs=rngs) for _ in range(layers)])
    self.ln = nnx.LayerNorm(dim, rngs=rngs)
    self.out = nnx.Linear(dim, num_agents * 5, rngs=rngs)

  def memory(self, obs, obs_valid):
    """O [B, A, H, D], valid [B, A, H] -> memory [B, A * H, D], mask [B, A * H]."""
    b, a, h, d = obs.shape
    mem = obs + self.agent_pos[...][None, :, None] + self.time_pos[...][None, None]
    mem = jnp.where(obs_valid[..., None], mem, 0.0)
    return mem.reshape(b, a * h, d), obs_valid.reshape(b, a * h)

  def __call__(self, x_k, k, memory, memory_mask, agent_mask):
    """x_k [B, A, T, 5] (normalised), k [B] -> x0_hat [B, A, T, 5]."""
    b, a, t, _ = x_k.shape
    x_k = jnp.where(agent_mask[:, :, None, None], x_k, 0.0)
    tokens = self.in_proj(x_k.transpose(0, 2, 1, 3).reshape(b, t, a * 5))     # [B, T, D]
    k_tok = self.k_mlp(sinusoidal_embedding(k, self.dim))[:, None]            # [B, 1, D]
    x = jnp.concatenate([k_tok, tokens], 1) + self.pos[...][None]
    causal = jnp.tril(jnp.ones((t + 1, t + 1), bool))[None, None]
    for blk in self.blocks:
      x = blk(x, memory, memory_mask, causal)
    y = self.out(self.ln(x[:, 1:]))                                           # [B, T, A * 5]
    y = y.reshape(b, t, a, 5).transpose(0, 2, 1, 3)
    return jnp.where(agent_mask[:, :, None, None], y, 0.0)
