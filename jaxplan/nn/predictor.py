"""The predictor behind a pure functional boundary: params pytree in, arrays out.

    net, params = init(key, batch, cfg)      # cfg: PredictorConfig
    enc = net.encode(params, batch)          # Encoding (memory, masks, current states)
    x0 = net.denoise(params, enc, x_k, k)    # one denoiser call
    actions = net.sample(params, enc, key, num_samples=M)   # [B, M, A, T, 5] via DDIM
    u0 = net.initial_controls(params, actions[:, 0, 0])     # [B, T, 2]
    w = net.cost_weights(params)             # dict of positive planner weights
    loss, metrics = net.loss(params, batch, key)             # DDPM x0 loss (pre-training)

Inside, the Flax NNX modules are split once (`nnx.split`) into a static graphdef and a params
state; every function merges them, so jit, vmap and grad see pure functions of `params`.
"""
import dataclasses
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import nnx

from jaxplan import clustering, diffusion
from jaxplan.ctrv import ctrv
from jaxplan.geometry import rotate_into
from jaxplan.nn.denoiser import Denoiser, FactorizedDenoiser
from jaxplan.nn.encoders import ENCODERS, MLP
from jaxplan.planner.dynamics import wrap_angle

PREDICTOR_KINDS = ('diffusion', 'gameformer')
ANCHORS = ('none', 'ctrv')
LOSS_SPACES = ('actions', 'states')
SAMPLE_SPACES = ('actions', 'states')
LOSS_WEIGHTINGS = ('uniform', 'min_snr')
RESIDUAL_FRAMES = ('ev', 'agent')
DENOISERS = ('joint', 'factorized')
LEARNED_WEIGHTS = ('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy', 'lane_heading')


@dataclasses.dataclass(frozen=True)
class PredictorConfig:
  kind: str = 'diffusion'         # 'diffusion' (ours) or 'gameformer' (jaxplan/nn/gameformer.py)
  encoder: str = 'graph'          # 'graph' (paper) or 'vector' (DIPP-style ablation)
  dim: int = 64
  heads: int = 4
  gat_layers: int = 2
  # edge types the lane-graph attention has projections for, the self loop included: 5 (the
  # paper's successor / predecessor / left / right), or 6 to read the CONFLICT edges that
  # data.conflict_distance > 0 adds (jaxplan/data/lane_graph.py; not in the paper)
  lane_edge_types: int = 5
  denoiser_layers: int = 2
  # 'joint' (the paper: one token per step holding every agent) or 'factorized' (one token per
  # agent and step, time and agent attention alternating: denoiser.FactorizedDenoiser)
  denoiser: str = 'joint'
  ff_mult: int = 4                # denoiser feed-forward width / dim
  memory_stride: int = 1          # history steps kept in the denoiser's memory: every k-th
  steps_per_token: int = 1        # future steps per denoiser token
  agent_head: bool = False        # add a per-agent output head to the joint denoiser
  diffusion_steps: int = 100
  schedule: str = 'cosine'
  ddim_steps: int = 20
  eta: float = 0.0
  num_samples: int = 10
  clip: float = 5.0
  action_scale: tuple = (1.0, 1.0, 0.05, 0.3, 0.3)   # normalises (dx, dy, dth, dvx, dvy)
  # What the diffusion sample x0 is relative to: 'none' (the actions themselves, the paper) or
  # 'ctrv' (the residual to each agent's constant turn rate and velocity actions, so x0 = 0 is
  # CTRV; not in the paper); dt is the data's step (s), used by the CTRV extrapolation
  anchor: str = 'none'
  dt: float = 0.1
  # The frame x0's planar vectors (dx, dy) and (dvx, dvy), or (x, y) and (vx, vy) with
  # sample_space 'states', are expressed in: 'ev' (the batch's EV frame, the paper) or 'agent'
  # (each agent's own frame at the current step: x along its heading, y to its left; not in the
  # paper). In the EV frame "this agent slows down" is a heading-dependent mix of both channels;
  # in its own frame it is one channel whatever the agent's heading (`to_agent_frame`)
  residual_frame: str = 'ev'
  # DDPM loss on the per-step actions ('actions', the paper) or on the states they integrate to
  # ('states': the cumulative error, diffusion.ddpm_loss(cumulative_axis); not in the paper)
  loss_space: str = 'actions'
  # What the diffusion sample x0 holds: the per-step actions ('actions', the paper) or the future
  # states themselves ('states': (x, y, heading, vx, vy) relative to the anchor's states, the
  # actions derived by differencing; not in the paper). With actions an output error of e per
  # step integrates to ~T e in position; with states it stays e (bench/results/denoiser_fit.md).
  # States are normalised by state_scale * ((t + 1) / T) ** state_scale_power at future step t
  # (0-based): with power 1 the scale grows as the anchor's error does, so every step's x0 is of
  # order 1; with 0 the scale is flat and the loss weighs every step's error in physical units
  # alike, as ADE does (loss_space must be 'states': the loss is on the states themselves)
  sample_space: str = 'actions'
  state_scale: tuple = (6.0, 6.0, 0.5, 2.5, 2.5)
  state_scale_power: float = 1.0
  # Weight of each diffusion step in the DDPM loss: 'uniform' (the paper) or 'min_snr'
  # (min(SNR_k, snr_gamma), normalised to mean 1: diffusion.min_snr_weights; not in the paper)
  loss_weighting: str = 'uniform'
  snr_gamma: float = 5.0
  # Noise draws per encoded scene in the DDPM loss: each draws its own diffusion step and noise,
  # the loss is their mean. The encoding is computed once, so n draws cost n denoiser passes
  # and one encoder pass, and the gradient's variance over the diffusion step drops; 1: the
  # paper (as MAR's diffusion batch multiplier, Li et al. 2024; not in the paper)
  noise_draws: int = 1
  # The share of training samples whose diffusion step is drawn from the steps the DDIM sampler
  # queries (diffusion.ddim_timesteps(diffusion_steps, ddim_steps): 99, 79, 59, 39, 19 at 100
  # and 5) instead of uniformly from all of them (0: the paper). With ddim_steps of them used at
  # test, the uniform draw spends (K - n) / K of the denoiser's training on steps no sample
  # visits; validation and evaluation must then sample at the same ddim_steps (config_check).
  # Not in the paper
  sampler_step_share: float = 0.0
  # (m, m/s) the encoder divides positions and velocities by (agents' histories, lane and
  # crosswalk points, speed limits) before its first layers; (1, 1): raw metres and m/s, the
  # paper. Raw EV-frame positions reach 50-100 m, so the motion LSTM's gates start saturated;
  # scaling them changed nothing measurable (bench/results/predictor_quality.md)
  input_scale: tuple = (1.0, 1.0)
  # A per-agent regression head on the agent's current encoding predicts the conditional mean
  # of x0 (its squared error, in the loss space, is added to the DDPM loss at mean_head_weight);
  # the diffusion then models x0's residual to that mean (held fixed in the DDPM target) and
  # every sample adds it back: a learned anchor on top of `anchor` (not in the paper)
  mean_head: bool = False
  mean_head_weight: float = 1.0
  # Preconditioning of the denoiser (Karras et al. 2022, EDM, in the variance-preserving form):
  # x0_hat = c_skip(k) x_k + c_out(k) F(c_in(k) x_k, k), so the network F sees unit-variance
  # inputs and predicts a unit-variance correction to the linear MMSE estimate c_skip x_k, for
  # x0 of standard deviation sigma_data (normalised units). False: x0_hat = F(x_k, k) (the paper)
  precondition: bool = False
  sigma_data: float = 0.5
  # A skip connection alone: x0_hat = c_skip(k) x_k + F(x_k, k), EDM's c_skip for sigma_data
  # (~1 at negligible noise, ~0 at pure noise) without its input / output scalings, so that the
  # near-identity at low noise is structural (bench/results/denoiser_fit.md); not in the paper
  skip_connection: bool = False
  temperature: float = 1.0        # DDIM's initial-noise scale at test (diffusion.ddim_sample)
  # Classifier-free guidance (Ho & Salimans 2022; not in the paper). cond_dropout: the share of
  # scenes whose DDPM loss sees the denoiser without the scene (no cross-attention memory, no
  # per-agent encoding: `without_scene`), so one network learns both x0(x_k | scene) and
  # x0(x_k | anchor only). guidance w: the DDIM samples use x0_c + w (x0_c - x0_u) (w = 0: plain
  # sampling; w > 0 needs cond_dropout > 0 in training). The joint stage's single-step sample is
  # never guided. Measured on configs/synthetic.py: guidance widens the samples and loses
  # accuracy at every w tried (bench/results/predictor_quality.md), so both are off.
  cond_dropout: float = 0.0
  guidance: float = 0.0
  # Multi-step samples drawn oversample * M at a time and reduced to M by k-means over every
  # agent's positions (`jaxplan.clustering.reduce_samples`, `reduce_iters` Lloyd iterations from
  # the first M draws; reduce 'mean': each cluster's mean, 'medoid': its member nearest the
  # centre). 1: M plain draws (the paper). Training's samples are never reduced (`sample`'s
  # oversample argument), so it is a sampling-only key (loop.SAMPLING_KEYS). Not in the paper
  oversample: int = 1
  reduce: str = 'mean'
  reduce_iters: int = 10
  fixed_weights: tuple = (('red_light', 10.0), ('safety', 10.0))
  # Learned weights are w_i = scale_i * n * softmax(mlp(1))_i (DIPP: softmax times fixed scales):
  # they trade off against each other but cannot all collapse to 0 under the cost loss.
  weight_scale: tuple = (('acc', 1.0), ('jerk', 1.0), ('lane_heading', 10.0), ('lane_xy', 2.0),
                         ('speed', 1.0), ('steer', 1.0), ('steer_rate', 1.0))

  @classmethod
  def from_config(cls, cfg) -> 'PredictorConfig':
    names = {f.name for f in dataclasses.fields(cls)}
    values = {}
    for k in cfg.keys():
      if k == 'gameformer':           # the GameFormer's own section (gameformer.GameFormerConfig)
        continue
      if k not in names:
        raise ValueError(f'predictor config: unknown key {k!r}; known: {sorted(names)}')
      v = cfg[k]
      values[k] = tuple(v) if isinstance(v, (list, tuple)) else v
    for key in ('fixed_weights', 'weight_scale'):
      if key in cfg.keys():
        values[key] = tuple(sorted(dict(cfg[key]).items()))
    out = cls(**values)
    if out.kind not in PREDICTOR_KINDS:
      raise ValueError(f'predictor config: kind must be one of {PREDICTOR_KINDS}, got {out.kind!r}')
    if out.encoder not in ENCODERS:
      raise ValueError(f'predictor config: encoder must be one of {sorted(ENCODERS)}, '
                       f'got {out.encoder!r}')
    if out.anchor not in ANCHORS:
      raise ValueError(f'predictor config: anchor must be one of {ANCHORS}, got {out.anchor!r}')
    if out.residual_frame not in RESIDUAL_FRAMES:
      raise ValueError(f'predictor config: residual_frame must be one of {RESIDUAL_FRAMES}, '
                       f'got {out.residual_frame!r}')
    if out.residual_frame == 'agent' and (out.action_scale[0] != out.action_scale[1]
                                          or out.action_scale[3] != out.action_scale[4]
                                          or out.state_scale[0] != out.state_scale[1]
                                          or out.state_scale[3] != out.state_scale[4]):
      raise ValueError("predictor config: residual_frame 'agent' rotates (x, y) and (vx, vy); "
                       'action_scale and state_scale need equal x / y and vx / vy entries')
    if out.denoiser not in DENOISERS:
      raise ValueError(f'predictor config: denoiser must be one of {DENOISERS}, '
                       f'got {out.denoiser!r}')
    if out.denoiser == 'factorized' and out.agent_head:
      raise ValueError('predictor config: agent_head adds a per-agent path to the joint '
                       'denoiser; the factorized one has per-agent tokens already (set '
                       'predictor.agent_head False with predictor.denoiser factorized)')
    if out.loss_space not in LOSS_SPACES:
      raise ValueError(f'predictor config: loss_space must be one of {LOSS_SPACES}, '
                       f'got {out.loss_space!r}')
    if out.sample_space not in SAMPLE_SPACES:
      raise ValueError(f'predictor config: sample_space must be one of {SAMPLE_SPACES}, '
                       f'got {out.sample_space!r}')
    if out.sample_space == 'states' and out.loss_space != 'states':
      raise ValueError("predictor config: sample_space 'states' diffuses the states, so its "
                       "loss is on the states; set predictor.loss_space 'states' with it")
    if len(out.state_scale) != 5 or min(out.state_scale) <= 0:
      raise ValueError('predictor config: state_scale needs 5 positive values')
    if not 0 <= out.state_scale_power <= 3:
      raise ValueError(f'predictor config: state_scale_power must be in [0, 3], got '
                       f'{out.state_scale_power}')
    if out.loss_weighting not in LOSS_WEIGHTINGS:
      raise ValueError(f'predictor config: loss_weighting must be one of {LOSS_WEIGHTINGS}, '
                       f'got {out.loss_weighting!r}')
    if not out.snr_gamma > 0:
      raise ValueError(f'predictor config: snr_gamma must be > 0, got {out.snr_gamma}')
    if out.mean_head and not out.mean_head_weight > 0:
      raise ValueError(f'predictor config: mean_head_weight must be > 0, got '
                       f'{out.mean_head_weight}')
    if out.lane_edge_types not in (5, 6):
      raise ValueError(f'predictor config: lane_edge_types must be 5 or 6 (with conflict edges), '
                       f'got {out.lane_edge_types!r}')
    if len(out.input_scale) != 2 or not all(float(x) > 0 for x in out.input_scale):
      raise ValueError(f'predictor config: input_scale needs 2 positive numbers (m, m/s), got '
                       f'{out.input_scale!r}')
    if not (isinstance(out.noise_draws, int) and out.noise_draws >= 1):
      raise ValueError(f'predictor config: noise_draws must be an integer >= 1, got '
                       f'{out.noise_draws!r}')
    if not 0 <= out.sampler_step_share <= 1:
      raise ValueError(f'predictor config: sampler_step_share must be in [0, 1], got '
                       f'{out.sampler_step_share}')
    if not out.temperature >= 0:
      raise ValueError(f'predictor config: temperature must be >= 0, got {out.temperature}')
    if not 0 <= out.cond_dropout < 1:
      raise ValueError(f'predictor config: cond_dropout must be in [0, 1), got {out.cond_dropout}')
    if not out.guidance >= 0:
      raise ValueError(f'predictor config: guidance must be >= 0, got {out.guidance}')
    if out.guidance > 0 and out.cond_dropout == 0:
      raise ValueError('predictor config: guidance > 0 needs the unconditional denoiser, which '
                       'only a model trained with cond_dropout > 0 has; set predictor.cond_dropout '
                       '(e.g. 0.1) for training, or guidance 0')
    if not (isinstance(out.oversample, int) and out.oversample >= 1):
      raise ValueError(f'predictor config: oversample must be an integer >= 1, got '
                       f'{out.oversample!r}')
    if out.reduce not in clustering.REDUCTIONS:
      raise ValueError(f'predictor config: reduce must be one of {clustering.REDUCTIONS}, got '
                       f'{out.reduce!r}')
    if not (isinstance(out.reduce_iters, int) and out.reduce_iters >= 0):
      raise ValueError(f'predictor config: reduce_iters must be an integer >= 0, got '
                       f'{out.reduce_iters!r}')
    if out.precondition and out.skip_connection:
      raise ValueError('predictor config: precondition already has the skip connection (c_skip); '
                       'set at most one of precondition and skip_connection')
    if not out.sigma_data > 0:
      raise ValueError(f'predictor config: sigma_data must be > 0, got {out.sigma_data}')
    if out.schedule not in diffusion.SCHEDULES:
      raise ValueError(f'predictor config: schedule must be one of {sorted(diffusion.SCHEDULES)}')
    if out.dim % out.heads:
      raise ValueError(f'predictor config: dim {out.dim} not divisible by heads {out.heads}')
    scale = dict(out.weight_scale)
    if set(scale) != set(LEARNED_WEIGHTS) or min(scale.values()) <= 0:
      raise ValueError(f'predictor config: weight_scale needs a positive value for each of '
                       f'{LEARNED_WEIGHTS}, got {scale}')
    if len(out.action_scale) != 5 or min(out.action_scale) <= 0:
      raise ValueError('predictor config: action_scale needs 5 positive values')
    return out


class Encoding(NamedTuple):
  memory: tuple             # per denoiser block (keys, values), each [B, heads, A * H', D / heads]
  memory_mask: jax.Array    # [B, A * H'] (H' history steps kept, see memory_stride)
  agent_mask: jax.Array     # [B, A] valid at the current step
  current: jax.Array        # [B, A, 5] current states (EV frame)
  agent_feat: jax.Array     # [B, A, D] encoder output at the current step (per-agent head)
  # [B, A, T, 5] what the samples are residuals to, physical: actions (sample_space 'actions')
  # or states (sample_space 'states'), see Predictor.anchor_actions / anchor_states
  anchor: jax.Array
  # [B, A, T, 5] normalised x0 the samples are residuals to (mean_head), or None (x0 itself)
  x0_mean: Optional[jax.Array] = None


class PredictorNet(nnx.Module):
  def __init__(self, cfg: PredictorConfig, num_agents, history, horizon, *, rngs: nnx.Rngs):
    # input_scale only where it scales: encoders registered before it existed keep working
    scale = ({} if tuple(cfg.input_scale) == (1.0, 1.0)
             else {'input_scale': tuple(cfg.input_scale)})
    if cfg.lane_edge_types != 5:
      scale['edge_types'] = cfg.lane_edge_types
    self.encoder = ENCODERS[cfg.encoder](cfg.dim, cfg.heads, cfg.gat_layers, rngs=rngs, **scale)
    args = (num_agents, horizon, history, cfg.dim, cfg.heads, cfg.denoiser_layers, cfg.ff_mult,
            cfg.memory_stride, cfg.steps_per_token)
    self.denoiser = (FactorizedDenoiser(*args, rngs=rngs) if cfg.denoiser == 'factorized'
                     else Denoiser(*args, cfg.agent_head, rngs=rngs))
    self.controls = MLP([horizon * 5, 2 * cfg.dim, horizon * 2], rngs=rngs)
    self.weights = MLP([1, 32, len(LEARNED_WEIGHTS)], rngs=rngs)
    self.mean_head = (MLP([cfg.dim, 2 * cfg.dim, horizon * 5], rngs=rngs) if cfg.mean_head
                      else None)


class PlanningHeads:
  """What every predictor kind shares (ours, `gameformer.GameFormerPredictor`): merging its
  params, the action normalisation, the control MLP and the cost-weight MLP. Needs `graphdef`,
  `cfg` (action_scale, weight_scale, fixed_weights) and `horizon` fields, and `controls` /
  `weights` MLPs in the network."""

  def _net(self, params):
    return nnx.merge(self.graphdef, params)

  def normalise(self, actions):
    return actions / jnp.asarray(self.cfg.action_scale)

  def states(self, enc, actions):
    """Actions [B, M, A, T, 5] -> states by cumulative sum from the current states."""
    return diffusion.actions_to_states(enc.current[:, None], actions)

  def initial_controls(self, params, ev_actions):
    """EV predicted actions [B, T, 5] (physical) -> initial controls [B, T, 2]."""
    b = ev_actions.shape[0]
    x = self.normalise(ev_actions).reshape(b, -1)
    return self._net(params).controls(x).reshape(b, self.horizon, 2)

  def cost_weights(self, params):
    return learned_cost_weights(self._net(params).weights(jnp.ones((1, 1)))[0],
                                self.cfg.weight_scale, self.cfg.fixed_weights)


@dataclasses.dataclass(frozen=True)
class Predictor(PlanningHeads):
  """Pure functions over `params`; hashable, so it can be a static argument or a closure."""
  graphdef: nnx.GraphDef
  cfg: PredictorConfig
  horizon: int
  # Optional replacement of the multi-step sampler (default: DDIM with cfg.ddim_steps, cfg.eta):
  # sampler(denoise_fn, schedule, shape, key) -> x0 [shape] (normalised, relative to the anchor:
  # `sample` turns it into actions with `to_actions`), denoise_fn(x_k, k [B]) -> x0_hat. Swap it
  # with dataclasses.replace(net, sampler=fn) and every evaluation that calls `sample` uses it
  # (examples/swap_sampler.py). Training's single-step sample is unaffected.
  sampler: Optional[Callable] = None

  @property
  def schedule(self):
    return diffusion.SCHEDULES[self.cfg.schedule](self.cfg.diffusion_steps)

  def encode(self, params, batch) -> Encoding:
    net = self._net(params)
    obs, agent_mask = net.encoder(batch)
    memory, mem_mask = net.denoiser.memory(obs, batch.agents_valid)
    anchor = (self.anchor_states(batch) if self.cfg.sample_space == 'states'
              else self.anchor_actions(batch))
    feat = obs[:, :, -1]
    mean = None
    if net.mean_head is not None:
      b, a = agent_mask.shape
      mean = jnp.where(agent_mask[:, :, None, None],
                       net.mean_head(feat).reshape(b, a, self.horizon, 5), 0.0)
    return Encoding(memory, mem_mask, agent_mask, batch.agents[:, :, -1], feat, anchor, mean)

  def anchor_actions(self, batch):
    """[B, A, T, 5] physical actions x0 = 0 stands for: zeros ('none') or each agent's CTRV
    actions ('ctrv'), zero for agents not valid now."""
    b, a = batch.agents.shape[:2]
    if self.cfg.anchor == 'none':
      return jnp.zeros((b, a, self.horizon, 5), batch.agents.dtype)
    cur = batch.agents[:, :, -1]
    act = diffusion.states_to_actions(cur, ctrv(batch, self.horizon, self.cfg.dt))
    return jnp.where(batch.agents_valid[:, :, -1, None, None], act, 0.0)

  def anchor_states(self, batch):
    """[B, A, T, 5] physical states x0 = 0 stands for with sample_space 'states': each agent's
    current state held ('none': zero actions) or its CTRV future ('ctrv'); agents not valid now
    hold their (padded) current state, so their actions are 0 as with `anchor_actions`."""
    cur = batch.agents[:, :, -1]
    held = jnp.broadcast_to(cur[:, :, None], cur.shape[:2] + (self.horizon, 5))
    if self.cfg.anchor == 'none':
      return held
    return jnp.where(batch.agents_valid[:, :, -1, None, None],
                     ctrv(batch, self.horizon, self.cfg.dt), held)

  def _state_scale(self):
    """[T, 5] the states' normalisation: state_scale * ((t + 1) / T) ** state_scale_power."""
    t = ((jnp.arange(self.horizon) + 1.0) / self.horizon) ** self.cfg.state_scale_power
    return t[:, None] * jnp.asarray(self.cfg.state_scale)

  def to_actions(self, enc: Encoding, x):
    """Normalised diffusion samples x [B, ..., A, T, 5] (relative to enc.anchor) -> physical
    actions [B, ..., A, T, 5]: unnormalised and added to the anchor, and with sample_space
    'states' differenced from the current states."""
    lead = (slice(None),) + (None,) * (x.ndim - 4)
    anchor = enc.anchor[lead]
    if self.cfg.residual_frame == 'agent':
      x = to_agent_frame(x, enc.current[lead][..., 2], inverse=True)
    if self.cfg.sample_space == 'actions':
      return self.unnormalise(x) + anchor
    states = x * self._state_scale() + anchor
    current = jnp.broadcast_to(enc.current[lead], states.shape[:-2] + (5,))
    return diffusion.states_to_actions(current, states)

  def denoise(self, params, enc: Encoding, x_k, k):
    """x_k [B, A, T, 5] normalised noisy x (actions, or states: sample_space), k [B] ->
    x0_hat [B, A, T, 5] (normalised)."""
    net = self._net(params)
    f = lambda x: net.denoiser(x, k, enc.memory, enc.memory_mask, enc.agent_mask, enc.agent_feat)
    if not (self.cfg.precondition or self.cfg.skip_connection):
      return f(x_k)
    c_in, c_skip, c_out = diffusion.preconditioning(self.schedule, k, self.cfg.sigma_data,
                                                    x_k.ndim)
    x0 = (c_skip * x_k + c_out * f(c_in * x_k) if self.cfg.precondition
          else c_skip * x_k + f(x_k))
    return jnp.where(enc.agent_mask[:, :, None, None], x0, 0.0)

  def unnormalise(self, x):
    return x * jnp.asarray(self.cfg.action_scale)

  def targets(self, batch, anchor=None):
    """Normalised ground-truth actions x0 [B, A, T, 5] (relative to `anchor_actions`, or to
    `anchor` [B, A, T, 5] where given: the encoding's) and their mask [B, A, T]. With
    sample_space 'states', the states relative to `anchor_states` (heading difference wrapped),
    valid where the step is logged and the agent is valid now, 0 elsewhere.

    A step is valid when it and the step before it are logged (and the agent is valid now).
    x0 is 0 at every other step: differences of zero-padded states there are jumps of tens
    of normalised units, and x0 also builds the noisy tokens x_k the denoiser sees, so masking
    only the loss would still feed them to the network. At masked steps x_k is then pure noise,
    as at sampling time, and nothing of the padded future reaches the network.
    """
    if self.cfg.sample_space == 'states':
      res = batch.future - (self.anchor_states(batch) if anchor is None else anchor)
      res = res.at[..., 2].set(wrap_angle(res[..., 2]))
      mask = batch.future_valid & batch.agents_valid[:, :, -1:]
      return jnp.where(mask[..., None], self._in_frame(batch, res / self._state_scale()),
                       0.0), mask
    actions = diffusion.states_to_actions(batch.agents[:, :, -1], batch.future)
    actions = actions - (self.anchor_actions(batch) if anchor is None else anchor)
    prev_valid = jnp.concatenate([batch.agents_valid[:, :, -1:], batch.future_valid[:, :, :-1]], -1)
    mask = batch.future_valid & prev_valid & batch.agents_valid[:, :, -1:]
    return jnp.where(mask[..., None], self._in_frame(batch, self.normalise(actions)), 0.0), mask

  def _in_frame(self, batch, x):
    """EV-frame residuals x [B, A, T, 5] in cfg.residual_frame (the scales are x / y
    symmetric, so normalising and rotating commute)."""
    if self.cfg.residual_frame == 'ev':
      return x
    return to_agent_frame(x, batch.agents[:, :, -1, 2])

  def predictor_loss(self, params, enc: Encoding, batch, key):
    """The predictor's own training loss given the encoding: DDPM in the x0 parameterisation
    over valid agent steps. (loss, metrics)"""
    x0, mask = self.targets(batch, enc.anchor)
    # time, in [B, A, T, 5]: the cumulative error of actions (states are scored as they are)
    axis = 2 if (self.cfg.loss_space == 'states' and self.cfg.sample_space == 'actions') else None
    weights = (diffusion.min_snr_weights(self.schedule, self.cfg.snr_gamma)
               if self.cfg.loss_weighting == 'min_snr' else None)
    metrics = {}
    if self.cfg.cond_dropout > 0:   # classifier-free guidance: some scenes train x0(x_k | anchor)
      key, drop_key = jax.random.split(key)
      drop = jax.random.bernoulli(drop_key, self.cfg.cond_dropout, (x0.shape[0],))
      enc = without_scene(enc, drop)
    if enc.x0_mean is not None:     # the mean head's regression, then x0's residual to it
      fit = diffusion.masked_square_error(enc.x0_mean - x0, mask[..., None], axis)
      metrics['mean_head_loss'] = fit
      x0 = (x0 - jax.lax.stop_gradient(enc.x0_mean)) * mask[..., None]
    focus = (diffusion.ddim_timesteps(self.cfg.diffusion_steps, self.cfg.ddim_steps)
             if self.cfg.sampler_step_share > 0 else None)
    one = lambda kk: diffusion.ddpm_loss(lambda x, k: self.denoise(params, enc, x, k),
                                         self.schedule, x0, mask[..., None], kk,
                                         cumulative_axis=axis, step_weights=weights,
                                         focus_steps=focus,
                                         focus_share=self.cfg.sampler_step_share)[0]
    if self.cfg.noise_draws == 1:
      loss = one(key)
    else:                    # n draws of (k, noise) against one encoding: their mean
      loss = jnp.mean(jax.vmap(one)(jax.random.split(key, self.cfg.noise_draws)))
    metrics['denoise_loss'] = loss
    if enc.x0_mean is not None:
      loss = loss + self.cfg.mean_head_weight * metrics['mean_head_loss']
    return loss, metrics

  def loss(self, params, batch, key):
    """`predictor_loss` of a batch (pre-training)."""
    return self.predictor_loss(params, self.encode(params, batch), batch, key)

  def sample(self, params, enc: Encoding, key, num_samples=None, num_steps=None, eta=None,
             single_step=False, oversample=None):
    """M joint futures as actions [B, M, A, T, 5] (physical units), one call for all M.
    oversample: draws per returned sample (None: cfg.oversample; training passes 1, so that
    the sampling-only key never changes what a run trains; the single-step sample is never
    reduced)."""
    m = num_samples or self.cfg.num_samples
    b, a = enc.agent_mask.shape
    shape = (b, a, self.horizon, 5)
    den = lambda x, k: self.denoise(params, enc, x, k)
    single = den
    w = self.cfg.guidance
    if w > 0:                       # classifier-free guidance (the DDIM path only)
      bare = without_scene(enc, jnp.ones((b,), bool))
      den = lambda x, k: (1 + w) * single(x, k) - w * self.denoise(params, bare, x, k)

    def one(k):
      if single_step:
        return diffusion.single_step_sample(single, self.schedule, shape, k, clip=self.cfg.clip)
      if self.sampler is not None:
        return self.sampler(den, self.schedule, shape, k)
      return diffusion.ddim_sample(den, self.schedule, shape, k,
                                   num_steps=num_steps or self.cfg.ddim_steps,
                                   eta=self.cfg.eta if eta is None else eta, clip=self.cfg.clip,
                                   temperature=self.cfg.temperature)
    k = 1 if single_step else (self.cfg.oversample if oversample is None else oversample)
    x = jnp.moveaxis(jax.vmap(one)(jax.random.split(key, m * k)), 0, 1)  # [B, k M, A, T, 5]
    if enc.x0_mean is not None:
      x = x + enc.x0_mean[:, None]
    actions = self.to_actions(enc, x)
    if k == 1:
      return actions
    # k-means over every existing agent's positions (relative to its current one)
    pos = jnp.cumsum(actions[..., :2], axis=-2)                           # [B, k M, A, T, 2]
    w = jnp.broadcast_to(enc.agent_mask[:, :, None, None], pos.shape[:1] + pos.shape[2:])
    return clustering.reduce_samples(actions, pos.reshape(b, m * k, -1),
                                     w.reshape(b, -1).astype(pos.dtype), m,
                                     self.cfg.reduce_iters, self.cfg.reduce)



def without_scene(enc: Encoding, drop) -> Encoding:
  """`enc` with the scene removed where drop [B] is True: no cross-attention memory (a query with
  no valid key gets a zero output) and a zero per-agent encoding. Which agents exist, their
  current states and the anchor stay, so x0 = 0 still means the anchor (CTRV, or standing
  still) and padding is unchanged. The unconditional half of classifier-free guidance. (With
  predictor.mean_head its x0_mean, an output of the scene, stays too: guidance then acts on the
  residual to it.)"""
  memory_mask = enc.memory_mask & ~drop[:, None]
  agent_feat = jnp.where(drop[:, None, None], 0.0, enc.agent_feat)
  return enc._replace(memory_mask=memory_mask, agent_feat=agent_feat)


def to_agent_frame(x, heading, inverse: bool = False):
  """Rotates the planar vectors of x [B, ..., A, T, 5] (channels 0-1 and 3-4) from the EV
  frame into each agent's frame, heading [B, ..., A] (rad, EV frame): x along the agent's
  heading, y to its left. inverse: from the agent's frame back into the EV frame."""
  h = (-heading if inverse else heading)[..., None]                  # [B, ..., A, 1] over T
  return jnp.concatenate([rotate_into(x[..., 0:2], h), x[..., 2:3], rotate_into(x[..., 3:5], h)],
                         -1)


def learned_cost_weights(raw, weight_scale, fixed_weights) -> dict:
  """Planner weights from the weight MLP's logits raw [n] (its output on the dummy input 1):
  scale_i * n * softmax(raw)_i over the n learned terms (equal to weight_scale when the logits
  are equal); collision (safety) and red-light weights fixed from the config."""
  share = jax.nn.softmax(raw) * len(LEARNED_WEIGHTS)
  scale = dict(weight_scale)
  w = {n: scale[n] * share[i] for i, n in enumerate(LEARNED_WEIGHTS)}
  w.update({n: jnp.asarray(v, jnp.float32) for n, v in fixed_weights})
  return w


def init(key, batch, cfg: PredictorConfig, abstract: bool = False):
  """Builds the networks for batches shaped like `batch`; returns (Predictor, params).
  abstract: params as ShapeDtypeStructs, nothing compiled or computed (a restore target)."""
  _, a, h, _ = batch.agents.shape
  t = batch.future.shape[2]
  build = lambda k: nnx.split(PredictorNet(cfg, a, h, t, rngs=nnx.Rngs(params=k)))
  # One compiled program: built eagerly, every initialiser op compiles on its own (~100
  # tiny XLA programs, ~10 s per process on 2 CPU cores); the values are the same.
  graphdef, params = jax.eval_shape(build, key) if abstract else jax.jit(build)(key)
  return Predictor(graphdef, cfg, t), params


def count_params(params) -> int:
  return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
