"""Planning methods compared in the paper's tables, each a pure function

    method(model, params, batch, key, num_samples, ddim_steps) -> Outcome

with the EV plan [B, T, >=3] (EV frame), the predicted joint futures used for minADE / minFDE
([B, M, A, T, 5] states, or None) and the planner's convergence flags. All share one predictor,
one planner and one metric implementation; `METHODS` maps the names used by configs and tables.

- ours: M DDIM samples, the planner against all M with the CVaR safety term; initial controls
  from the control MLP on the medoid sample's EV actions (a sample, not an average of modes).
- dipp: the same samples, one prediction (the medoid: the sample closest to all others) fed to
  the same planner with the same cost and the same initial controls (DIPP-style
  single-prediction planning): ours and dipp differ only in the futures the planner sees.
- il: imitation: the EV trajectory of one predicted joint sample (no planner).
- il_prediction: the EV trajectory of the sample with the smallest prediction error on the
  surrounding agents. This choice uses the ground truth (as the paper defines the baseline).
- ctrv: no learned prediction of the surrounding agents: their constant turn rate and velocity
  futures, planner with M = 1; the initial controls are ours (the control MLP on the medoid
  sample's EV actions), so only the futures the planner sees differ from ours.
- no_init: ours with zero initial controls instead of the control MLP.
- oracle: the planner against the logged future of the surrounding agents (ground truth) as its
  one prediction, with ours' initial controls: what perfect prediction would give this planner
  and cost (only the futures the planner sees differ from ours).
- gameformer: a GameFormer predictor (jaxplan/nn/gameformer.py, trained as its own model),
  the same planner and cost against its most likely joint mode; initial controls from the
  control MLP on that mode's EV actions (the seed paper's GameFormer row).
- gameformer_modes: the same model, the planner against all its modes under CVaR (ours with a
  GameFormer predictor), same initial controls.
- swap_weights: ours with the planner's default weights swapped in at test time for the learned
  ones of a model trained with learned weights (`PlanningModel.fixed_weights`). Not the paper's
  "no learnable cost function", which is a model *trained* with constant weights
  (config.train.learn_weights = False) and evaluated as ours.

Every row that plans (ours, dipp, ctrv, oracle, swap_weights, m*) starts from the same initial
controls for the same key; no_init from zeros.
"""
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxplan import diffusion
from jaxplan.ctrv import ctrv
from jaxplan.nn.gameformer import GameFormerPredictor


class Outcome(NamedTuple):
  plan: jax.Array                    # [B, T, >=3] EV (x, y, heading, ...)
  predictions: Optional[jax.Array]   # [B, M, A, T, 5] predicted states or None
  converged: jax.Array               # [B] float (1 where the planner converged; 1 without one)
  init: Optional[jax.Array] = None   # [B, T, 2] the planner's initial controls (None: no planner)
  ok: Optional[jax.Array] = None     # [B] bool: the planner's inputs were usable (PlanResult.ok)


def sample_futures(model, params, batch, key, num_samples, ddim_steps):
  """The predictor's M DDIM samples: (actions [B, M, A, T, 5], states [B, M, A, T, 5]).
  Called with arrays, it runs the one compiled sampling program of (model, M, steps) that every
  method shares (`_sample_program`); under an outer jit it is traced inline."""
  return _sample_program(model, num_samples, ddim_steps)(params, batch, key)


@functools.lru_cache(maxsize=64)
def _sample_program(model, num_samples, ddim_steps):
  def sample(params, batch, key):
    net = model.net
    enc = net.encode(params, batch)
    actions = net.sample(params, enc, key, num_samples=num_samples, num_steps=ddim_steps)
    return actions, diffusion.actions_to_states(enc.current[:, None], actions)
  return jax.jit(sample)


def plan_test_setting(model, params, batch, actions, u0):
  """`model.plan` in the test setting from u0 (PlanResult). Like `sample_futures`, one compiled
  program per model (and shape: M = 1 and M samples compile once each) shared by every
  method. actions and u0 are first laid out on the mesh of the batch (or of the params): glue
  computed op by op from an unsharded batch (CTRV, the logged future) would otherwise reach the
  program without the mesh the samples carry, and compile it again."""
  return _plan_program(model)(params, batch, *_on_mesh((actions, u0), batch, params))


def _on_mesh(tree, batch, params):
  """tree's arrays sharded like batch.agents over their leading axis when that is a
  NamedSharding, else replicated on the mesh of the first params leaf that has one; unchanged
  under a trace or without a mesh."""
  if isinstance(batch.agents, jax.core.Tracer):
    return tree
  s = getattr(batch.agents, 'sharding', None)
  if isinstance(s, jax.sharding.NamedSharding):
    spec = jax.sharding.PartitionSpec(*s.spec[:1])
  else:
    s = next((x.sharding for x in jax.tree.leaves(params)
              if isinstance(getattr(x, 'sharding', None), jax.sharding.NamedSharding)), None)
    spec = jax.sharding.PartitionSpec()
  return tree if s is None else jax.device_put(tree, jax.sharding.NamedSharding(s.mesh, spec))


@functools.lru_cache(maxsize=64)
def _plan_program(model):
  return jax.jit(lambda params, batch, actions, u0: model.plan(params, batch, actions,
                                                               model.test, u0=u0)[0])


def medoid(states, valid):
  """Index [B] of the sample with the smallest summed distance to the other samples.
  states [B, M, N, T, >=2], valid [B, N, T]."""
  xy = states[..., :2]
  d = jnp.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)           # [B, M, M, N, T]
  d = (d * valid[:, None, None]).sum((-1, -2))
  return jnp.argmin(d.sum(-1), -1)


# The glue between the two stages is jitted too (small programs, compiled in well under a second
# each; op by op it cost 10-18 % of a batch's time, bench/results/eval.md); inside an outer jit
# it is traced inline.
def _plan_states(model, params, batch, states, u0):
  actions = diffusion.states_to_actions(batch.agents[:, None, :, -1], states)
  return plan_test_setting(model, params, batch, actions, u0)


@jax.jit
def _medoid_actions(actions, states, batch):
  """The medoid sample's actions [B, 1, A, T, 5]."""
  valid = batch.agents_valid[:, :, -1:] & jnp.ones_like(batch.future_valid)
  pick = medoid(states, valid)
  return jnp.take_along_axis(actions, pick[:, None, None, None, None], 1)


@functools.partial(jax.jit, static_argnums=0)
def _ours_u0(model, params, actions, states, batch):
  """Initial controls [B, T, 2] shared by the planning rows: the control MLP on the medoid
  sample's EV actions."""
  return model.net.initial_controls(params, _medoid_actions(actions, states, batch)[:, 0, 0])


def ours(model, params, batch, key, num_samples, ddim_steps):
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  u0 = _ours_u0(model, params, actions, states, batch)
  res = plan_test_setting(model, params, batch, actions, u0)
  return Outcome(res.states, states, res.converged.astype(jnp.float32), u0, res.ok)


def no_init(model, params, batch, key, num_samples, ddim_steps):
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  b, _, _, t, _ = actions.shape
  u0 = jnp.zeros((b, t, 2))
  res = plan_test_setting(model, params, batch, actions, u0)
  return Outcome(res.states, states, res.converged.astype(jnp.float32), u0, res.ok)


def dipp(model, params, batch, key, num_samples, ddim_steps):
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  one = _medoid_actions(actions, states, batch)                        # [B, 1, A, T, 5]
  u0 = _ours_u0(model, params, actions, states, batch)
  res = plan_test_setting(model, params, batch, one, u0)
  return Outcome(res.states, states, res.converged.astype(jnp.float32), u0, res.ok)


def il(model, params, batch, key, num_samples, ddim_steps):
  _, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  return Outcome(states[:, 0, 0], states, jnp.ones(states.shape[0]))


def il_prediction(model, params, batch, key, num_samples, ddim_steps):
  _, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  valid = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
  err = jnp.linalg.norm(states[:, :, 1:, :, :2] - batch.future[:, None, 1:, :, :2], axis=-1)
  err = (err * valid[:, None]).sum((-1, -2))                           # [B, M]
  best = jnp.argmin(err, -1)                                           # uses the ground truth
  ev = jnp.take_along_axis(states[:, :, 0], best[:, None, None, None], 1)[:, 0]
  return Outcome(ev, states, jnp.ones(states.shape[0]))


def ctrv_planner(model, params, batch, key, num_samples, ddim_steps):
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  u0 = _ours_u0(model, params, actions, states, batch)           # the learned initial controls
  t = batch.future.shape[2]
  pred = _ctrv(batch, t, model.planner.dt)[:, None]                    # [B, 1, A, T, 5]
  res = _plan_states(model, params, batch, pred, u0)
  return Outcome(res.states, pred, res.converged.astype(jnp.float32), u0, res.ok)


_ctrv = jax.jit(ctrv, static_argnums=(1, 2))


@jax.jit
def logged_future(batch):
  """The logged future as one prediction [B, 1, A, T, 5]; invalid logged steps hold the
  agent's last valid state (its current state before the first valid one)."""
  fut, ok = batch.future, batch.future_valid
  fill = jax.lax.associative_scan(jnp.maximum, jnp.where(ok, jnp.arange(fut.shape[2]), -1), axis=2)
  held = jnp.take_along_axis(fut, jnp.maximum(fill, 0)[..., None], 2)
  cur = jnp.broadcast_to(batch.agents[:, :, -1:, :fut.shape[-1]], fut.shape)
  return jnp.where((fill >= 0)[..., None], held, cur)[:, None]


def oracle(model, params, batch, key, num_samples, ddim_steps):
  """The planner against the logged future as its single prediction (uses the ground truth: an
  upper bound on what better prediction can give this planner and cost), from ours' initial
  controls."""
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  u0 = _ours_u0(model, params, actions, states, batch)
  logged = logged_future(batch)
  res = _plan_states(model, params, batch, logged, u0)
  return Outcome(res.states, logged, res.converged.astype(jnp.float32), u0, res.ok)


def _plan_modes(model, params, batch, key, num_samples, ddim_steps, top_only):
  """GameFormer rows: the planner against the most likely joint mode (top_only) or all the
  returned modes, from the control MLP on the most likely mode's EV actions (sample 0:
  `GameFormerPredictor.sample` returns modes by descending joint score)."""
  actions, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  u0 = model.net.initial_controls(params, actions[:, 0, 0])
  res = plan_test_setting(model, params, batch, actions[:, :1] if top_only else actions, u0)
  return Outcome(res.states, states, res.converged.astype(jnp.float32), u0, res.ok)


def gameformer(model, params, batch, key, num_samples, ddim_steps):
  """GameFormer baseline (a model with predictor.kind 'gameformer'): the planner, DIPP's cost,
  against the most likely joint mode as its one prediction; minADE over all returned modes."""
  return _plan_modes(model, params, batch, key, num_samples, ddim_steps, top_only=True)


def gameformer_modes(model, params, batch, key, num_samples, ddim_steps):
  """Ours with a GameFormer predictor: the planner against all its modes as samples under
  CVaR, from the same initial controls as `gameformer`."""
  return _plan_modes(model, params, batch, key, num_samples, ddim_steps, top_only=False)


METHODS = {'ours': ours, 'dipp': dipp, 'il': il, 'il_prediction': il_prediction,
           'ctrv': ctrv_planner, 'no_init': no_init, 'oracle': oracle, 'gameformer': gameformer,
           'gameformer_modes': gameformer_modes}


def primary_method(model) -> str:
  """The row a model is validated and compared by: 'gameformer' for a GameFormer predictor
  (its M modes are not samples, and it has no DIPP-style medoid), else 'ours'."""
  return 'gameformer' if isinstance(model.net, GameFormerPredictor) else 'ours'


@functools.lru_cache(maxsize=64)
def jitted_method(model, method_fn, num_samples, ddim_steps):
  """A method as (params, batch, key) -> its Outcome, cached per (model, method, M, steps).

  The methods of `METHODS` are run with arrays, so their two expensive stages are the shared
  compiled programs of `sample_futures` (one per model, M and steps) and `plan_test_setting`
  (one per model and prediction shape), and the glue between them (medoid, CTRV, the logged
  future, the control MLP) runs op by op. A whole evaluation then compiles the sampler once and
  the planner once per number of predictions, not both again for every row (each took 10-15 s
  on 2 CPU cores); every part that runs a method on batches of one shape and sharding (open
  loop, the true-distribution metrics, the figures, a closed loop planning as many scenes as
  an open-loop batch, training's validation) reuses them. Any other method_fn (one written in
  a REPL) is jitted as a whole."""
  def method(params, batch, key):
    return method_fn(model, params, batch, key, num_samples, ddim_steps)
  method.__name__ = method_fn.__name__                   # jit(ours) in compile logs, profiles
  return method if method_fn in METHODS.values() else jax.jit(method)
