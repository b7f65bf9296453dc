"""The GameFormer baseline (Huang et al., ICCV 2023): level-k interactive decoding of joint modes.

    net, params = init(key, batch, cfg)                      # cfg: GameFormerConfig
    enc = net.encode(params, batch)                          # GFEncoding
    levels = net.decode(params, enc)                         # [Level] * (levels + 1)
    actions = net.sample(params, enc, key, num_samples=M)    # [B, M, A, T, 5], M <= modes
    loss, metrics = net.loss(params, batch, key)             # level-wise GMM + score losses

Same boundary as `predictor.Predictor` (encode / sample / loss / initial_controls /
cost_weights), so the training loop, the planner, the evaluation and the configs run it
unchanged (`config.predictor.kind = 'gameformer'`; `configs/gameformer.py`).

The decoder (`../shared/reference/dipp-gameformer.md` section 2.3):
- level 0: query[a, m] = O_a + mode_emb[m] + agent_emb[a] cross-attends the scene context; a
  GMM head gives per step (mu_x, mu_y, log sigma_x, log sigma_y), offset by the agent's current
  xy, and a score per mode;
- level k = 1..K: the previous level's trajectories of every agent and mode are encoded (MLP
  over per-step (x, y, cos h, sin h, vx, vy, length, width), max over time, + type embedding),
  averaged over modes with softmax(score) weights, and mixed by self-attention over agents: one
  future token per agent. Agent a's queries (previous level's content + the encoding of its own
  previous-level modes) cross-attend [the other agents' future tokens, the scene context]; its
  own future token is masked. Level k reads only level k - 1 (and the scene).
- loss, summed over levels: the Gaussian NLL of the *joint* best mode (argmin over modes of the
  summed per-agent mean L2 at every 5th step, 4::5 as the reference), log sigma clipped to
  [-clip, clip], as mean over scored steps + mean over the EV's steps; cross-entropy of every
  agent's scores against that mode (label smoothing 0.2); for k >= 1, interaction_weight times
  the reference's potential sum 1 / (d + 1) [d < radius] between each agent's level-k modes and
  the other agents' level-(k - 1) modes (same joint mode).

Deviations from the reference, so the comparison isolates the decoder: the scene encoder is
ours (`encoders.ENCODERS[cfg.encoder]`, the EV frame, shared by all agents; GameFormer runs a
6-layer fusion transformer once per agent in that agent's frame), and its context tokens are
the encoder's per-agent features at every memory_stride-th history step (the denoiser's
memory). Modes are joint: mode m of every agent forms joint mode m (the reference's loss picks
the best mode jointly), and the joint log-score of mode m is sum_a log_softmax(s_a)_m over the
valid agents; `sample` returns modes in descending joint score, headings and velocities
derived from the mean xy (heading held where an agent moves < 0.05 m in a step). For CPU
budgets the future encoder and the potential may read every `future_stride`-th step (the
reference: every step; configs/default.py: 5, where each level otherwise cost as much as our
whole pre-training step).
"""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxplan import diffusion
from jaxplan.nn import predictor as predictor_lib
from jaxplan.nn.encoders import ENCODERS, MLP, AttentionBlock

# keys of config.predictor the GameFormer shares with the diffusion predictor
SHARED_KEYS = ('encoder', 'dim', 'heads', 'gat_layers', 'memory_stride', 'action_scale',
               'fixed_weights', 'weight_scale')


@dataclasses.dataclass(frozen=True)
class GameFormerConfig:
  encoder: str = 'graph'
  dim: int = 64
  heads: int = 4
  gat_layers: int = 2
  memory_stride: int = 4          # context tokens: every k-th history step of the encoder output
  levels: int = 2                 # K interaction levels after level 0 (reference WOMD: 4)
  modes: int = 6                  # joint modes
  score_smoothing: float = 0.2    # label smoothing of the score cross-entropy
  log_sigma_clip: float = 2.0     # |log sigma| bound in the NLL
  interaction_weight: float = 0.1  # weight of the level-k potential-field loss
  interaction_radius: float = 3.0  # m, the potential acts below this distance
  best_mode_stride: int = 5       # best mode by the L2 at steps stride-1::stride
  # the future encoder and the interaction loss read every k-th predicted step, ending at the
  # last (the reference: every step; each level then costs as much as our whole denoiser step)
  future_stride: int = 1
  action_scale: tuple = (1.0, 1.0, 0.05, 0.3, 0.3)
  fixed_weights: tuple = (('red_light', 10.0), ('safety', 10.0))
  weight_scale: tuple = (('acc', 1.0), ('jerk', 1.0), ('lane_heading', 10.0), ('lane_xy', 2.0),
                         ('speed', 1.0), ('steer', 1.0), ('steer_rate', 1.0))

  @classmethod
  def from_config(cls, cfg) -> 'GameFormerConfig':
    """From config.predictor: the shared keys plus its `gameformer` section."""
    values = {k: cfg[k] for k in SHARED_KEYS if k in cfg.keys()}
    values['action_scale'] = tuple(values.get('action_scale', cls.action_scale))
    for key in ('fixed_weights', 'weight_scale'):
      if key in values:
        values[key] = tuple(sorted(dict(values[key]).items()))
    names = {f.name for f in dataclasses.fields(cls)} - set(SHARED_KEYS)
    section = cfg.get('gameformer', {})
    for k in section.keys():
      if k not in names:
        raise ValueError(f'predictor.gameformer: unknown key {k!r}; known: {sorted(names)}')
      values[k] = section[k]
    out = cls(**values)
    if out.encoder not in ENCODERS:
      raise ValueError(f'predictor config: encoder must be one of {sorted(ENCODERS)}, '
                       f'got {out.encoder!r}')
    if out.dim % out.heads:
      raise ValueError(f'predictor config: dim {out.dim} not divisible by heads {out.heads}')
    if (out.levels < 0 or out.modes < 1 or out.log_sigma_clip <= 0 or out.best_mode_stride < 1
        or out.future_stride < 1):
      raise ValueError(f'predictor.gameformer: needs levels >= 0, modes >= 1, log_sigma_clip > 0,'
                       f' best_mode_stride >= 1, future_stride >= 1; got {dict(section)}')
    if not 0 <= out.score_smoothing < 1 or out.interaction_weight < 0:
      raise ValueError('predictor.gameformer: score_smoothing in [0, 1), interaction_weight >= 0')
    return out


class GFEncoding(NamedTuple):
  context: jax.Array        # [B, K, D] scene context tokens
  context_mask: jax.Array   # [B, K]
  agent_mask: jax.Array     # [B, A] valid at the current step
  current: jax.Array        # [B, A, 5] current states (EV frame)
  agent_feat: jax.Array     # [B, A, D] encoder output at the current step
  agents_size: jax.Array    # [B, A, 2]
  agents_type: jax.Array    # [B, A] int


class Level(NamedTuple):
  mu: jax.Array             # [B, A, M, T, 2] mean positions (EV frame)
  log_sigma: jax.Array      # [B, A, M, T, 2] (unclipped)
  scores: jax.Array         # [B, A, M] mode logits
  content: jax.Array        # [B, A, M, D] decoder features (the next level's queries)


class GMMHead(nnx.Module):
  """Query features [..., D] -> (mu offsets [..., T, 2], log sigma [..., T, 2], score [...])."""

  def __init__(self, dim, horizon, *, rngs):
    self.horizon = horizon
    self.traj = nnx.Sequential(nnx.Linear(dim, 2 * dim, rngs=rngs), jax.nn.elu,
                               nnx.Linear(2 * dim, horizon * 4, rngs=rngs))
    self.score = MLP([dim, dim, 1], rngs=rngs)

  def __call__(self, x):
    out = self.traj(x).reshape(x.shape[:-1] + (self.horizon, 4))
    return out[..., :2], out[..., 2:], self.score(x)[..., 0]


class FutureEncoder(nnx.Module):
  """Trajectories [B, A, M, T, 2] (+ current state, size, type) -> features [B, A, M, D]."""

  def __init__(self, dim, *, rngs):
    self.mlp = MLP([8, dim, dim], rngs=rngs)
    self.type_embed = nnx.Embed(4, dim, rngs=rngs)

  def __call__(self, mu, current, size, agent_type, dt, stride=1):
    states = trajectory_states(mu, current[:, :, None], dt)            # [B, A, M, T, 5]
    states = states[..., _strided(states.shape[-2], stride), :]
    size = jnp.broadcast_to(size[:, :, None, None], states.shape[:-1] + (2,))
    feats = jnp.concatenate([states[..., :2], jnp.cos(states[..., 2:3]),
                             jnp.sin(states[..., 2:3]), states[..., 3:5], size], -1)
    return jnp.max(self.mlp(feats), axis=-2) + self.type_embed(agent_type)[:, :, None]


def _strided(t: int, stride: int):
  """Every stride-th of t steps, ending at the last one (static numpy indices)."""
  return np.arange(t - 1, -1, -stride)[::-1]


def trajectory_states(xy, current, dt):
  """Positions [..., T, 2] from current states [..., 5] -> states [..., T, 5]: heading of each
  step's displacement (held from the previous step, or the current heading, where the agent
  moves < 0.05 m), velocity = displacement / dt."""
  current = jnp.broadcast_to(current, xy.shape[:-2] + current.shape[-1:])
  prev = jnp.concatenate([current[..., None, :2], xy[..., :-1, :]], -2)
  d = xy - prev
  moving = jnp.sum(d * d, -1) > 0.05 ** 2                             # [..., T]
  safe = jnp.where(moving[..., None], d, jnp.ones_like(d))             # atan2'(0, 0) is nan
  raw = jnp.where(moving, jnp.arctan2(safe[..., 1], safe[..., 0]), current[..., None, 2])

  def hold(earlier, later):      # the latest moving step's heading (a gather's scatter-add
    (h0, m0), (h1, m1) = earlier, later    # backward is slow on CPU; a scan is not)
    return jnp.where(m1, h1, h0), m0 | m1
  heading, _ = jax.lax.associative_scan(hold, (raw, moving), axis=-1)
  return jnp.concatenate([xy, heading[..., None], d / dt], -1)


class GameFormerNet(nnx.Module):
  def __init__(self, cfg: GameFormerConfig, num_agents, history, horizon, *, rngs: nnx.Rngs):
    d = cfg.dim
    self.encoder = ENCODERS[cfg.encoder](d, cfg.heads, cfg.gat_layers, rngs=rngs)
    self.context_steps = tuple(range(history - 1, -1, -cfg.memory_stride))[::-1]
    self.agent_pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (num_agents, d)))
    self.time_pos = nnx.Param(0.02 * jax.random.normal(rngs.params(),
                                                       (len(self.context_steps), d)))
    self.mode_emb = nnx.Param(jax.random.normal(rngs.params(), (cfg.modes, d)))
    self.level0 = AttentionBlock(d, cfg.heads, rngs=rngs)
    self.head0 = GMMHead(d, horizon, rngs=rngs)
    self.futures = nnx.List([FutureEncoder(d, rngs=rngs) for _ in range(cfg.levels)])
    self.mixers = nnx.List([AttentionBlock(d, cfg.heads, rngs=rngs) for _ in range(cfg.levels)])
    self.decoders = nnx.List([AttentionBlock(d, cfg.heads, rngs=rngs) for _ in range(cfg.levels)])
    self.heads = nnx.List([GMMHead(d, horizon, rngs=rngs) for _ in range(cfg.levels)])
    self.controls = MLP([horizon * 5, 2 * d, horizon * 2], rngs=rngs)
    self.weights = MLP([1, 32, len(predictor_lib.LEARNED_WEIGHTS)], rngs=rngs)


def _cross(block, query, keys, key_mask, query_mask):
  """block(query [B, A, M, D], keys [B, K, D]) with a per-agent key mask [B, A, K]: every
  scene's keys are projected once for all its agents' queries."""
  b, a, m, d = query.shape
  q_mask = jnp.broadcast_to(query_mask[:, :, None], (b, a, m)).reshape(b, a * m)
  k_mask = jnp.broadcast_to(key_mask[:, :, None], (b, a, m, key_mask.shape[-1]))
  out = block(query.reshape(b, a * m, d), keys, k_mask.reshape(b, a * m, -1), q_mask)
  return out.reshape(b, a, m, d)


@dataclasses.dataclass(frozen=True)
class GameFormerPredictor(predictor_lib.PlanningHeads):
  """Pure functions over `params`; hashable (a static argument or closure under jit)."""
  graphdef: nnx.GraphDef
  cfg: GameFormerConfig
  horizon: int
  dt: float = 0.1

  def encode(self, params, batch) -> GFEncoding:
    net = self._net(params)
    obs, agent_mask = net.encoder(batch)                              # [B, A, H, D]
    steps = np.asarray(net.context_steps)
    ctx, ctx_valid = obs[:, :, steps], batch.agents_valid[:, :, steps]
    b, a, h, d = ctx.shape
    ctx = ctx + net.agent_pos[...][None, :, None] + net.time_pos[...][None, None]
    ctx = jnp.where(ctx_valid[..., None], ctx, 0.0).reshape(b, a * h, d)
    return GFEncoding(ctx, ctx_valid.reshape(b, a * h), agent_mask, batch.agents[:, :, -1],
                      obs[:, :, -1], batch.agents_size, batch.agents_type)

  def _keys(self, enc: GFEncoding):
    """The scene context as keys [B, K, D] and its mask per agent [B, A, K]."""
    b, a = enc.agent_mask.shape
    return enc.context, jnp.broadcast_to(enc.context_mask[:, None], (b, a, enc.context.shape[1]))

  def level(self, params, enc: GFEncoding, k: int, prev: Level = None) -> Level:
    """Level k's output from the scene and level k - 1's output `prev` only (k >= 1), or
    level 0 (k = 0, prev unused)."""
    net = self._net(params)
    b, a = enc.agent_mask.shape
    origin = enc.current[:, :, None, None, :2]
    keys, key_mask = self._keys(enc)
    if k == 0:
      query = (enc.agent_feat[:, :, None] + net.mode_emb[...][None, None]
               + net.agent_pos[...][None, :, None])                    # [B, A, M, D]
      content = _cross(net.level0, query, keys, key_mask, enc.agent_mask)
      mu, log_sigma, scores = net.head0(content)
      return Level(mu + origin, log_sigma, scores, content)
    i = k - 1
    feats = net.futures[i](prev.mu, enc.current, enc.agents_size, enc.agents_type, self.dt,
                           self.cfg.future_stride)
    prob = jax.nn.softmax(prev.scores, -1)[..., None]                  # [B, A, M, 1]
    token = jnp.where(enc.agent_mask[..., None], jnp.sum(prob * feats, 2), 0.0)   # [B, A, D]
    token = net.mixers[i](token, token, enc.agent_mask, enc.agent_mask)
    f_mask = ~jnp.eye(a, dtype=bool)[None] & enc.agent_mask[:, None, :]   # own token masked
    content = _cross(net.decoders[i], prev.content + feats, jnp.concatenate([token, keys], 1),
                     jnp.concatenate([f_mask, key_mask], 2), enc.agent_mask)
    mu, log_sigma, scores = net.heads[i](content)
    return Level(mu + origin, log_sigma, scores, content)

  def decode(self, params, enc: GFEncoding) -> tuple:
    """Every level's output, level 0 first: (levels + 1) `Level`s."""
    out = [self.level(params, enc, 0)]
    for k in range(1, self.cfg.levels + 1):
      out.append(self.level(params, enc, k, out[-1]))
    return tuple(out)

  def joint_log_score(self, level: Level, agent_mask):
    """log p(joint mode m) = sum over valid agents of log_softmax(scores)_m: [B, M]."""
    logp = jax.nn.log_softmax(level.scores, -1)
    return jnp.sum(jnp.where(agent_mask[..., None], logp, 0.0), 1)

  def sample(self, params, enc: GFEncoding, key=None, num_samples=None, num_steps=None,
             eta=None, single_step=False, oversample=None):
    """The top num_samples joint modes of the last level by joint score, as actions
    [B, M, A, T, 5] (physical units). Deterministic: key, num_steps, eta, single_step and
    oversample are accepted for the predictor interface and unused."""
    del key, num_steps, eta, single_step, oversample
    m = num_samples or self.cfg.modes
    if m > self.cfg.modes:
      raise ValueError(f'GameFormer predicts {self.cfg.modes} modes, {m} asked for: set '
                       f'eval.num_samples (and train.joint_samples) <= predictor.gameformer.modes')
    last = self.decode(params, enc)[-1]
    order = jnp.argsort(-self.joint_log_score(last, enc.agent_mask), -1)[:, :m]   # [B, M]
    mu = jnp.take_along_axis(last.mu, order[:, None, :, None, None], 2)          # [B,A,M,T,2]
    states = trajectory_states(mu, enc.current[:, :, None], self.dt)
    states = jnp.where(enc.agent_mask[:, :, None, None, None], states,
                       enc.current[:, :, None, None])
    cur = jnp.broadcast_to(enc.current[:, :, None], states.shape[:-2] + (5,))
    actions = diffusion.states_to_actions(cur, states)
    return jnp.moveaxis(actions, 2, 1)

  def predictor_loss(self, params, enc: GFEncoding, batch, key=None):
    """The reference's loss summed over levels (module docstring): (loss, metrics)."""
    del key
    levels = self.decode(params, enc)
    valid = batch.future_valid & enc.agent_mask[..., None]              # [B, A, T]
    total, metrics = 0.0, {}
    for i, lv in enumerate(levels):
      nll, ce, best = level_loss(lv, batch.future[..., :2], valid, self.cfg)
      total = total + nll + ce
      metrics[f'gmm_nll_{i}'], metrics[f'score_ce_{i}'] = nll, ce
      if i:
        steps = _strided(lv.mu.shape[-2], self.cfg.future_stride)
        inter = interaction_loss(lv.mu[..., steps, :], levels[i - 1].mu[..., steps, :],
                                 enc.agent_mask, self.cfg.interaction_radius)
        total = total + self.cfg.interaction_weight * inter
        metrics[f'interaction_{i}'] = inter
    metrics['gameformer_loss'] = total
    return total, metrics

  def loss(self, params, batch, key=None):
    return self.predictor_loss(params, self.encode(params, batch), batch, key)


def best_mode(mu, target, valid, stride: int):
  """The joint best mode [B]: argmin over modes of the sum over agents of the mean L2 at steps
  stride-1::stride (valid ones). mu [B, A, M, T, 2], target [B, A, T, 2], valid [B, A, T]."""
  sl = slice(stride - 1, None, stride)
  err = jnp.linalg.norm(mu[..., sl, :] - target[:, :, None, sl], axis=-1)   # [B, A, M, T']
  v = valid[:, :, None, sl].astype(err.dtype)
  per_agent = jnp.sum(jnp.where(v > 0, err, 0.0), -1) / jnp.maximum(v.sum(-1), 1.0)
  return jnp.argmin(per_agent.sum(1), -1)


def level_loss(lv: Level, target, valid, cfg: GameFormerConfig):
  """(GMM NLL of the joint best mode, score cross-entropy, best [B]) for one level."""
  best = best_mode(jax.lax.stop_gradient(lv.mu), target, valid, cfg.best_mode_stride)
  onehot = jax.nn.one_hot(best, lv.mu.shape[2], dtype=lv.mu.dtype)[:, None, :, None, None]
  pick = lambda x: jnp.sum(onehot * x, 2)              # not a gather: its backward is slow
  mu, log_sigma = pick(lv.mu), jnp.clip(pick(lv.log_sigma), -cfg.log_sigma_clip,
                                        cfg.log_sigma_clip)
  z = jnp.where(valid[..., None], (target - mu) * jnp.exp(-log_sigma), 0.0)
  nll = jnp.sum(log_sigma + 0.5 * z * z, -1)                           # [B, A, T]
  v = valid.astype(nll.dtype)
  nll = jnp.where(valid, nll, 0.0)
  all_steps = nll.sum() / jnp.maximum(v.sum(), 1.0)
  ev = nll[:, 0].sum() / jnp.maximum(v[:, 0].sum(), 1.0)
  m = lv.scores.shape[-1]
  smooth = cfg.score_smoothing
  label = jax.nn.one_hot(best, m) * (1 - smooth) + smooth / m            # [B, M]
  ce = -jnp.sum(label[:, None] * jax.nn.log_softmax(lv.scores, -1), -1)  # [B, A]
  agents = jnp.any(valid, -1).astype(ce.dtype)
  ce = jnp.sum(ce * agents) / jnp.maximum(agents.sum(), 1.0)
  return all_steps + ev, ce, best


def interaction_loss(mu, prev_mu, agent_mask, radius: float):
  """Mean over agents, modes and steps of sum_{b != a} 1 / (d + 1) [d < radius], d the distance
  between agent a's mode-m position (this level) and agent b's (previous level, held fixed as
  the level-k game's opponents). mu, prev_mu [B, A, M, T, 2]; agent_mask [B, A]."""
  prev_mu = jax.lax.stop_gradient(prev_mu)
  a = agent_mask.shape[1]
  pair = agent_mask[:, :, None] & agent_mask[:, None, :] & ~jnp.eye(a, dtype=bool)[None]
  diff = mu[:, :, None] - prev_mu[:, None]                             # [B, A, A', M, T, 2]
  sq = jnp.sum(diff * diff, -1)
  apart = sq > 1e-12                                                   # norm' at 0 is nan
  d = jnp.where(apart, jnp.sqrt(jnp.where(apart, sq, 1.0)), 0.0)
  pot = jnp.where((d < radius) & pair[..., None, None], 1.0 / (d + 1.0), 0.0)
  per_agent = pot.sum(2).mean((-1, -2))                                # [B, A]
  w = agent_mask.astype(per_agent.dtype)
  return jnp.sum(per_agent * w) / jnp.maximum(w.sum(), 1.0)


def init(key, batch, cfg: GameFormerConfig, dt: float = 0.1, abstract: bool = False):
  """Builds the networks for batches shaped like `batch`; returns (GameFormerPredictor, params)
  (abstract: ShapeDtypeStructs, as `predictor.init`)."""
  _, a, h, _ = batch.agents.shape
  t = batch.future.shape[2]
  build = lambda k: nnx.split(GameFormerNet(cfg, a, h, t, rngs=nnx.Rngs(params=k)))
  graphdef, params = jax.eval_shape(build, key) if abstract else jax.jit(build)(key)
  return GameFormerPredictor(graphdef, cfg, t, dt), params
