"""Predictor + planner: the function the paper trains end to end and evaluates.

    model = PlanningModel.create(config, batch, key) -> (model, params)
    actions = model.net.sample(params, model.net.encode(params, batch), key)   # [B, M, A, T, 5]
    result, sa_states = model.plan(params, batch, actions, model.test)

`PlanningModel` is a frozen (hashable) dataclass of static pieces; everything that changes in
training is in `params`. Swap a piece in a REPL with `dataclasses.replace(model, planner=...)`.
"""
import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxplan import diffusion
from jaxplan.nn import gameformer, predictor as predictor_lib
from jaxplan.planner import PlannerConfig, plan as plan_fn


class SolverSettings(NamedTuple):
  iterations: int
  step_size: float
  tol: float
  adaptive: bool = False   # Levenberg-Marquardt step control (planner.gauss_newton.solve)
  track_best: bool = False  # return the lowest-cost iterate, not the last (DIPP's test setting)

  @classmethod
  def from_config(cls, c) -> 'SolverSettings':
    flags = {k: c.get(k, False) for k in ('adaptive', 'track_best')}
    for k, v in flags.items():
      if not isinstance(v, bool):
        raise ValueError(f'planner config: solver setting {k} must be True or False, got {v!r}')
    out = cls(int(c.iterations), float(c.step_size), float(c.tol), **flags)
    if out.iterations < 1 or not 0 < out.step_size <= 1 or out.tol < 0:
      raise ValueError(f'planner config: solver settings need iterations >= 1, 0 < step_size <= 1, '
                       f'tol >= 0; got {dict(c)}')
    return out


def predictor_config(c):
  """config.predictor -> PredictorConfig (kind 'diffusion', ours) or GameFormerConfig (kind
  'gameformer', the baseline of jaxplan/nn/gameformer.py); raises ValueError on a bad field."""
  pcfg = predictor_lib.PredictorConfig.from_config(c)
  return gameformer.GameFormerConfig.from_config(c) if pcfg.kind == 'gameformer' else pcfg


def ev_state(batch):
  """[B, 4] EV state (x, y, heading, speed) at the current step, EV frame."""
  cur = batch.agents[:, 0, -1]
  return jnp.stack([cur[:, 0], cur[:, 1], cur[:, 2], jnp.hypot(cur[:, 3], cur[:, 4])], -1)


def constant_weights(config) -> tuple:
  """((name, value), ...): every planner weight constant, the learned ones at
  config.planner.default_weights (the paper's "no learnable cost function": trained so)."""
  w = {**dict(config.planner.default_weights), **dict(config.planner.fixed_weights)}
  return tuple(sorted(w.items()))


@dataclasses.dataclass(frozen=True)
class PlanningModel:
  net: predictor_lib.Predictor    # or gameformer.GameFormerPredictor (same interface)
  planner: PlannerConfig
  train: SolverSettings          # DIPP/paper: 2 iterations, step 0.4
  test: SolverSettings           # 50 iterations, step 0.2, tol 1e-2, the best iterate
  # ((name, value), ...): constant planner weights instead of the weight MLP's (a model trained
  # with config.train.learn_weights = False; the weight MLP is then unused and gets no gradient)
  fixed_weights: Optional[tuple] = None

  @classmethod
  def create(cls, config, batch, key, abstract: bool = False):
    """Builds the predictor for batches shaped like `batch`; returns (model, params).
    abstract: params as ShapeDtypeStructs (the target of a checkpoint restore: the ~10 s
    compile of the initialisers is skipped)."""
    pcfg = predictor_config(config.predictor)
    # the fixed (never learned) weights have one home: config.planner.fixed_weights
    pcfg = dataclasses.replace(
        pcfg, fixed_weights=tuple(sorted(dict(config.planner.fixed_weights).items())))
    if isinstance(pcfg, gameformer.GameFormerConfig):
      net, params = gameformer.init(key, batch, pcfg, dt=float(config.data.dt), abstract=abstract)
    else:
      net, params = predictor_lib.init(key, batch, pcfg, abstract=abstract)
    return cls(net, PlannerConfig.from_config(config.planner),
               SolverSettings.from_config(config.planner.train),
               SolverSettings.from_config(config.planner.test),
               fixed_weights=None if config.train.learn_weights else constant_weights(config)), params

  def weights(self, params) -> dict:
    """Planner weights for the configured terms (learned unless `fixed_weights` is set)."""
    w = dict(self.fixed_weights) if self.fixed_weights else self.net.cost_weights(params)
    return {k: jnp.asarray(v, jnp.float32) for k, v in w.items() if k in self.planner.terms}

  def plan(self, params, batch, actions, settings: SolverSettings, *, u0=None,
           sample_valid=None):
    """Plans against M predicted joint futures.

    Args:
      batch: Batch [B, ...]. actions: [B, M, A, T, 5] predicted actions (physical units), EV at
        agent 0. settings: solver settings (self.train or self.test).
      u0: optional [B, T, 2] initial controls; default: the control MLP on sample 0's EV actions.
      sample_valid: optional [B, M] bool.

    Returns:
      (PlanResult with states [B, T, 4], predicted states [B, M, A, T, 5]).
    """
    cur = batch.agents[:, :, -1]
    states = diffusion.actions_to_states(cur[:, None], actions)
    if u0 is None:
      u0 = self.net.initial_controls(params, actions[:, 0, 0])
    res = plan_fn(ev_state(batch), u0, states[:, :, 1:, :, :3], batch.agents_size[:, 1:],
                  batch.agents_valid[:, 1:, -1], batch.route, batch.speed_limit,
                  self.weights(params), cfg=self.planner, ev_size=batch.agents_size[:, 0],
                  iterations=settings.iterations, step_size=settings.step_size, tol=settings.tol,
                  adaptive=settings.adaptive, track_best=settings.track_best,
                  sample_valid=sample_valid)
    return res, states
