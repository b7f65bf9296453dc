"""The minGPT-style transformer denoiser (as Diffusion Policy's TransformerForDiffusion).

Tokenisation: one token per `steps_per_token` future steps holding the joint action of all A
agents over those steps (g x A x 5 numbers, (dx, dy, dtheta, dvx, dvy) per agent and step, or
their residuals to CTRV with predictor.anchor 'ctrv'), so
the sequence is T / g tokens long whatever A is, and joint structure between agents is modelled
inside each token. g = 1 is the paper's one token per step; the CPU default uses g = 2, which
halves the sequence (and the sampling cost) at the price of a coarser causal mask. The diffusion step k enters
as a sinusoidal embedding turned into a token prepended to the sequence; self-attention over
[k, a_1..a_T] is causal. The conditioning memory is O_t flattened over (agent, time) [A * H, D]
with learned agent and time position embeddings, attended by cross-attention whose keys and
values are computed once per scene (not per step or sample). Output: the clean
sample x0 for every token. Padded agents' inputs are zeroed, so their noise cannot leak.

`FactorizedDenoiser` (predictor.denoiser 'factorized'; not in the paper) keeps one token per
agent and `steps_per_token` steps instead, [B, A, T/g, D], and alternates causal attention over
each agent's own time axis with attention across the valid agents at the same time (as Scene
Transformer / SceneDiffuser factorise it), then cross-attends the same memory. No agent's
future has to share a token with ten others, at A times the tokens.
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


class CrossAttention(nnx.Module):
  """Multi-head cross-attention whose keys and values are computed once per encoding
  (`keys_values`) and reused by every denoising step and sample."""

  def __init__(self, dim, heads, *, rngs: nnx.Rngs):
    self.heads = heads
    self.q = nnx.Linear(dim, dim, rngs=rngs)
    self.kv = nnx.Linear(dim, 2 * dim, rngs=rngs)
    self.o = nnx.Linear(dim, dim, rngs=rngs)

  def keys_values(self, memory):
    """memory [B, S, D] -> (k, v) each [B, heads, S, D / heads]."""
    b, s, d = memory.shape
    kv = self.kv(memory).reshape(b, s, 2, self.heads, d // self.heads)
    return kv[:, :, 0].transpose(0, 2, 1, 3), kv[:, :, 1].transpose(0, 2, 1, 3)

  def __call__(self, x, kv, mask):
    """x [B, Q, D], kv from keys_values, mask [B, S] -> [B, Q, D] (0 where no key is valid)."""
    k, v = kv
    b, q_len, d = x.shape
    q = self.q(x).reshape(b, q_len, self.heads, d // self.heads).transpose(0, 2, 1, 3)
    logits = jnp.einsum('bhqd,bhsd->bhqs', q, k) / jnp.sqrt(d // self.heads)
    logits = jnp.where(mask[:, None, None, :], logits, -1e30)
    w = jax.nn.softmax(logits, -1) * mask[:, None, None, :]
    out = jnp.einsum('bhqs,bhsd->bhqd', w, v).transpose(0, 2, 1, 3).reshape(b, q_len, d)
    return jnp.where(jnp.any(mask, -1)[:, None, None], self.o(out), 0.0)


class DecoderBlock(nnx.Module):
  """Pre-norm: x += causal SelfAttn(LN x); x += CrossAttn(LN x, memory); x += FF(LN x)."""

  def __init__(self, dim, heads, ff_mult=4, *, rngs: nnx.Rngs):
    self.ln1, self.ln2, self.ln3 = (nnx.LayerNorm(dim, rngs=rngs) for _ in range(3))
    self.self_attn = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False,
                                            keep_rngs=False)
    self.cross_attn = CrossAttention(dim, heads, rngs=rngs)
    self.ff = MLP([dim, ff_mult * dim, dim], rngs=rngs)

  def __call__(self, x, kv, memory_mask, causal):
    x = x + self.self_attn(self.ln1(x), mask=causal, decode=False)
    x = x + self.cross_attn(self.ln2(x), kv, memory_mask)
    return x + self.ff(self.ln3(x))


class _SceneMemory:
  """The cross-attention memory both denoisers share: needs `memory_steps`, `agent_pos`,
  `time_pos` and `blocks` (each with a `cross_attn`)."""

  def memory(self, obs, obs_valid):
    """O [B, A, H, D], valid [B, A, H] -> (per-block cross-attention keys/values, mask [B, A*H'])
    with H' the kept history steps (every memory_stride-th, ending at the current one).

    Computed once per scene: every denoising step and every sample reuses it."""
    steps = np.asarray(self.memory_steps)
    obs, obs_valid = obs[:, :, steps], obs_valid[:, :, steps]
    b, a, h, d = obs.shape
    mem = obs + self.agent_pos[...][None, :, None] + self.time_pos[...][None, None]
    mem = jnp.where(obs_valid[..., None], mem, 0.0).reshape(b, a * h, d)
    return tuple(blk.cross_attn.keys_values(mem) for blk in self.blocks), obs_valid.reshape(b, a * h)


def _memory_steps(history, memory_stride):
  """Kept history steps: every memory_stride-th, always including the current (last) one."""
  return tuple(range(history - 1, -1, -memory_stride))[::-1]


class Denoiser(_SceneMemory, nnx.Module):
  def __init__(self, num_agents, horizon, history, dim, heads, layers, ff_mult=4,
               memory_stride=1, steps_per_token=1, agent_head=False, *, rngs: nnx.Rngs):
    if horizon % steps_per_token:
      raise ValueError(f'denoiser: horizon {horizon} not divisible by steps_per_token '
                       f'{steps_per_token}')
    self.num_agents, self.horizon, self.dim = num_agents, horizon, dim
    self.steps_per_token = steps_per_token
    n_tok = horizon // steps_per_token
    # memory keeps every memory_stride-th history step, always including the current one
    self.memory_steps = _memory_steps(history, memory_stride)
    self.in_proj = nnx.Linear(steps_per_token * num_agents * 5, dim, rngs=rngs)
    self.k_mlp = MLP([dim, 2 * dim, dim], rngs=rngs)
    init = nnx.initializers.normal(0.02)
    self.pos = nnx.Param(init(rngs.params(), (n_tok + 1, dim)))
    self.agent_pos = nnx.Param(init(rngs.params(), (num_agents, dim)))
    self.time_pos = nnx.Param(init(rngs.params(), (len(self.memory_steps), dim)))
    self.blocks = nnx.List([DecoderBlock(dim, heads, ff_mult, rngs=rngs) for _ in range(layers)])
    self.ln = nnx.LayerNorm(dim, rngs=rngs)
    self.out = nnx.Linear(dim, steps_per_token * num_agents * 5, rngs=rngs)
    # Optional per-agent path: each agent's own current encoding -> its T x 5 actions, added to
    # the joint tokens' output. Joint tokens must route all A agents through a few attention
    # heads; at small widths that bottleneck dominates the error (see the closing note of #5).
    # It sees the agent's own noisy actions and the diffusion step too, so its output still
    # depends on the noise (a head on the encoding alone collapses the M samples to one).
    self.agent_head = (MLP([2 * dim + horizon * 5, 2 * dim, horizon * 5], rngs=rngs)
                       if agent_head else None)

  def __call__(self, x_k, k, memory, memory_mask, agent_mask, agent_feat=None):
    """x_k [B, A, T, 5] (normalised), k [B], agent_feat [B, A, D] (O at the current step, used by
    the per-agent head) -> x0_hat [B, A, T, 5]."""
    b, a, t, _ = x_k.shape
    g = self.steps_per_token
    n = t // g
    x_k = jnp.where(agent_mask[:, :, None, None], x_k, 0.0)
    tokens = self.in_proj(x_k.transpose(0, 2, 1, 3).reshape(b, n, g * a * 5))  # [B, T/g, D]
    k_emb = self.k_mlp(sinusoidal_embedding(k, self.dim))                     # [B, D]
    k_tok = k_emb[:, None]                                                    # [B, 1, D]
    x = jnp.concatenate([k_tok, tokens], 1) + self.pos[...][None]
    causal = jnp.tril(jnp.ones((n + 1, n + 1), bool))[None, None]
    for blk, kv in zip(self.blocks, memory):
      x = blk(x, kv, memory_mask, causal)
    y = self.out(self.ln(x[:, 1:]))                                           # [B, T/g, g*A*5]
    y = y.reshape(b, t, a, 5).transpose(0, 2, 1, 3)
    if self.agent_head is not None:
      inp = jnp.concatenate([agent_feat, jnp.broadcast_to(k_emb[:, None], (b, a, self.dim)),
                             x_k.reshape(b, a, t * 5)], -1)
      y = y + self.agent_head(inp).reshape(b, a, t, 5)
    return jnp.where(agent_mask[:, :, None, None], y, 0.0)


class FactorizedBlock(nnx.Module):
  """Pre-norm, on tokens x [B, A, n, D]: causal attention over each agent's n time tokens,
  attention across the valid agents at each time token, cross-attention to the memory, FF."""

  def __init__(self, dim, heads, ff_mult=4, *, rngs: nnx.Rngs):
    self.ln1, self.ln2, self.ln3, self.ln4 = (nnx.LayerNorm(dim, rngs=rngs) for _ in range(4))
    mha = lambda: nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False,
                                         keep_rngs=False)
    self.time_attn, self.agent_attn = mha(), mha()
    self.cross_attn = CrossAttention(dim, heads, rngs=rngs)
    self.ff = MLP([dim, ff_mult * dim, dim], rngs=rngs)

  def __call__(self, x, kv, memory_mask, agent_mask, causal):
    """x [B, A, n, D], agent_mask [B, A], causal [1, 1, n, n] -> [B, A, n, D]."""
    b, a, n, d = x.shape
    h = self.ln1(x).reshape(b * a, n, d)
    x = x + self.time_attn(h, mask=causal, decode=False).reshape(b, a, n, d)
    h = self.ln2(x).transpose(0, 2, 1, 3).reshape(b * n, a, d)
    keys = jnp.broadcast_to(agent_mask[:, None], (b, n, a)).reshape(b * n, 1, 1, a)
    h = self.agent_attn(h, mask=keys, decode=False)
    x = x + h.reshape(b, n, a, d).transpose(0, 2, 1, 3)
    h = self.cross_attn(self.ln3(x).reshape(b, a * n, d), kv, memory_mask)
    x = x + h.reshape(b, a, n, d)
    return x + self.ff(self.ln4(x))


class FactorizedDenoiser(_SceneMemory, nnx.Module):
  """One token per (agent, g future steps); same interface and memory as `Denoiser`. The
  diffusion step's embedding, the agent's own current encoding and its slot embedding are added
  to each of its tokens (there is no prepended step token: every token carries it)."""

  def __init__(self, num_agents, horizon, history, dim, heads, layers, ff_mult=4,
               memory_stride=1, steps_per_token=1, *, rngs: nnx.Rngs):
    if horizon % steps_per_token:
      raise ValueError(f'denoiser: horizon {horizon} not divisible by steps_per_token '
                       f'{steps_per_token}')
    self.num_agents, self.horizon, self.dim = num_agents, horizon, dim
    self.steps_per_token = steps_per_token
    self.memory_steps = _memory_steps(history, memory_stride)
    self.in_proj = nnx.Linear(steps_per_token * 5, dim, rngs=rngs)
    self.feat_proj = nnx.Linear(dim, dim, rngs=rngs)
    self.k_mlp = MLP([dim, 2 * dim, dim], rngs=rngs)
    init = nnx.initializers.normal(0.02)
    self.pos = nnx.Param(init(rngs.params(), (horizon // steps_per_token, dim)))
    self.agent_pos = nnx.Param(init(rngs.params(), (num_agents, dim)))
    self.time_pos = nnx.Param(init(rngs.params(), (len(self.memory_steps), dim)))
    self.blocks = nnx.List([FactorizedBlock(dim, heads, ff_mult, rngs=rngs)
                            for _ in range(layers)])
    self.ln = nnx.LayerNorm(dim, rngs=rngs)
    self.out = nnx.Linear(dim, steps_per_token * 5, rngs=rngs)

  def __call__(self, x_k, k, memory, memory_mask, agent_mask, agent_feat=None):
    """x_k [B, A, T, 5] (normalised), k [B], agent_feat [B, A, D] (O at the current step)
    -> x0_hat [B, A, T, 5]."""
    b, a, t, _ = x_k.shape
    g = self.steps_per_token
    n = t // g
    x_k = jnp.where(agent_mask[:, :, None, None], x_k, 0.0)
    x = self.in_proj(x_k.reshape(b, a, n, g * 5))                             # [B, A, n, D]
    cond = (self.k_mlp(sinusoidal_embedding(k, self.dim))[:, None] + self.feat_proj(agent_feat)
            + self.agent_pos[...][None])                                      # [B, A, D]
    x = x + cond[:, :, None] + self.pos[...][None, None]
    causal = jnp.tril(jnp.ones((n, n), bool))[None, None]
    for blk, kv in zip(self.blocks, memory):
      x = blk(x, kv, memory_mask, agent_mask, causal)
    y = self.out(self.ln(x)).reshape(b, a, t, 5)
    return jnp.where(agent_mask[:, :, None, None], y, 0.0)
