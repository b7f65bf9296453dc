"""Loss functions of the two training stages and the jitted-able pure train step.

Stage 'pretrain': the DDPM x0 loss alone. Stage 'joint' (paper): one predicted joint future by a
single denoising step from pure noise; its EV actions give the initial controls; the planner runs
the training setting (2 GN iterations, step 0.4) against the predicted surrounding agents; the
losses are l1 L_pred + l2 L_cost + l3 L_plan (+ an optional DDPM term), and gradients flow through
the planner's unrolled iterations into the predictor, the control MLP and the cost weights.
"""
from typing import Callable

import jax
import jax.numpy as jnp
import optax

from jaxplan import diffusion
from jaxplan.model import PlanningModel
from jaxplan.train import losses
from jaxplan.train.state import TrainState, ema_update, step_key

STAGES = ('pretrain', 'joint')


def pretrain_loss(model: PlanningModel, params, batch, key, loss_weights=None, ev_only=False,
                  **unused):
  """The DDPM loss over every valid agent, or (ev_only: the vanilla-IL network) over the EV's
  future alone: the surrounding agents' logged futures are replaced by standing still at their
  current states, so no information about them reaches the network (not even through the noisy
  joint sample the denoiser sees), while their histories stay inputs."""
  if ev_only:
    t = batch.future.shape[2]
    still = jnp.repeat(batch.agents[:, 1:, -1:, :batch.future.shape[-1]], t, axis=2)
    still = still.at[..., 3:].set(0.0)                                 # zero velocity
    batch = batch.replace(future=batch.future.at[:, 1:].set(still))
  loss, metrics = model.net.loss(params, batch, key)
  return loss, {'loss': loss, **metrics}


def joint_loss(model: PlanningModel, params, batch, key, loss_weights, cost_scale=1.0,
               include_ev=True, include_agents=True, planner_grad_to_agents=True,
               planner_grad_to_ev=True, joint_samples=1, prediction_score='l1',
               joint_sample_steps=0, planner_grad_scale=1.0, **unused):
  """Returns (total, metrics) for one batch.

  loss_weights: mapping with prediction, cost, planning, denoise; L_cost = cost_scale * mean
  final planner cost. include_ev / include_agents: score the EV's / the surrounding agents'
  predicted trajectories in L_pred (the paper: agents only).
  planner_grad_to_agents: let the planner's losses reach the predicted surrounding agents (the
  paper: yes); False stops that gradient (the EV's actions still train the control MLP path).
  planner_grad_to_ev: let the planner's losses reach the predictor through the EV's predicted
  actions (the input of the control MLP; paper: yes). With both False the predictor trains on
  its own losses only, and the control MLP and cost weights on the planner's.
  joint_samples: M samples per scene (the paper: 1); the planner plans against all of them with
  its CVaR safety term, as at test time, its initial controls from sample 0's EV actions (the
  samples are exchangeable).
  prediction_score: L_pred as 'l1' (smooth-L1 of each sample against the log, averaged over the
  samples: the paper's, which rewards every sample for sitting on the conditional median, i.e.
  collapse) or 'energy' (the energy score of the M samples against the log, a proper scoring
  rule: `losses.energy_prediction_loss`; needs M >= 2 to reward spread).
  joint_sample_steps: 0 draws the samples by one denoising step from pure noise (the paper); K > 0
  by the test-time sampler (DDIM) in K steps, differentiated through the chain, so L_pred scores
  the distribution the planner sees at test time.
  planner_grad_scale: the factor on the planner's gradient where it reaches the predictor (on the
  paths the two flags above leave open; 1: the paper). The forward pass is unchanged; the control
  MLP and the cost weights get the planner's gradient in full.
  """
  if prediction_score not in ('l1', 'energy'):      # before any work: fail fast, by name
    raise ValueError(f"prediction_score must be 'l1' or 'energy', got {prediction_score!r}")
  k_sample, k_denoise = jax.random.split(key)
  net = model.net
  enc = net.encode(params, batch)
  if joint_sample_steps:
    actions = net.sample(params, enc, k_sample, num_samples=joint_samples,
                         num_steps=joint_sample_steps, oversample=1)             # [B,M,A,T,5]
  else:
    actions = net.sample(params, enc, k_sample, num_samples=joint_samples, single_step=True)
  plan_actions = scale_gradient(actions, planner_grad_scale)
  if not planner_grad_to_agents:
    plan_actions = plan_actions.at[:, :, 1:].set(jax.lax.stop_gradient(actions[:, :, 1:]))
  if not planner_grad_to_ev:
    plan_actions = plan_actions.at[:, :, :1].set(jax.lax.stop_gradient(actions[:, :, :1]))
  res, _ = model.plan(params, batch, plan_actions, model.train)
  states = diffusion.actions_to_states(enc.current[:, None], actions)
  if prediction_score == 'energy':
    pred = losses.energy_prediction_loss(states, batch.future, batch.future_valid,
                                         batch.agents_valid, include_ev, include_agents)
  else:
    pred = jnp.mean(jax.vmap(
        lambda s: losses.prediction_loss(s, batch.future, batch.future_valid, batch.agents_valid,
                                         include_ev, include_agents), 1)(states))
  terms = {
      'prediction': pred,
      'cost': cost_scale * jnp.mean(res.cost),
      'planning': losses.planning_loss(res.states, batch.future[:, 0], batch.future_valid[:, 0]),
  }
  if loss_weights.get('denoise', 0.0):     # the predictor's own loss (DDPM; GameFormer's GMM)
    terms['denoise'], _ = net.predictor_loss(params, enc, batch, k_denoise)
  total = losses.total_loss(terms, loss_weights)
  return total, {'loss': total, **{f'{k}_loss': v for k, v in terms.items()}}


def scale_gradient(x, scale: float):
  """x in the forward pass (exactly); `scale` times the incoming gradient in the backward."""
  if scale == 1.0:
    return x
  frozen = jax.lax.stop_gradient(x)
  return frozen + scale * (x - frozen)


LOSSES = {'pretrain': pretrain_loss, 'joint': joint_loss}


# the parameter groups of the planner's own parts (the control MLP and the cost-weight MLP);
# every other group is the predictor's
PLANNER_GROUPS = ('controls', 'weights')


def top_group(path) -> str:
  """The top-level parameter group of a pytree key path (e.g. 'controls', 'predictor')."""
  return getattr(path[0], 'key', getattr(path[0], 'name', None))


def check_planner_groups(params, who: str):
  """Raises naming `who` unless some top-level group of `params` is in PLANNER_GROUPS (a tree
  without them would have every leaf taken for the predictor's)."""
  names = {top_group(path) for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]}
  if not names & set(PLANNER_GROUPS):
    raise ValueError(f'{who}: no planner group {PLANNER_GROUPS} among the parameters\' '
                     f'top-level groups {sorted(map(str, names))}')


def scale_predictor_updates(updates, factor: float):
  """The updates of every top-level group outside PLANNER_GROUPS (the predictor's) times
  factor: with Adam, that group's learning rate times factor. factor 1 returns them as they are."""
  if factor == 1.0:
    return updates
  check_planner_groups(updates, 'scale_predictor_updates')
  return jax.tree_util.tree_map_with_path(
      lambda path, u: u if top_group(path) in PLANNER_GROUPS else u * factor, updates)


def make_train_step(model: PlanningModel, tx: optax.GradientTransformation, stage: str,
                    loss_weights=None, cost_scale: float = 1.0, ema_decay: float = 0.0,
                    predictor_lr_scale: float = 1.0, **joint_options) -> Callable:
  """Returns train_step(state, batch) -> (state, metrics): pure, jit it (sharding-agnostic).
  A state with an `ema` gets it updated with `ema_decay` (`state.ema_update`). In the joint
  stage the predictor's updates are scaled by predictor_lr_scale (`scale_predictor_updates`;
  train.joint_predictor_lr_scale): the planner's parts learn at the schedule's rate, the
  predictor at that fraction of it. The optimiser's state is the same either way.

  The step's key is fold_in(state.key, state.step), so the same (state, batch) always gives the
  same result and a resumed run continues bit for bit.
  """
  if stage not in LOSSES:
    raise ValueError(f'train stage must be one of {STAGES}, got {stage!r}')
  loss_fn = LOSSES[stage]
  lw = dict(loss_weights or {})

  def train_step(state: TrainState, batch):
    grad_fn = jax.value_and_grad(lambda p: loss_fn(model, p, batch, step_key(state), lw,
                                                     cost_scale=cost_scale, **joint_options),
                                 has_aux=True)
    (_, metrics), grads = grad_fn(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    if stage == 'joint':
      updates = scale_predictor_updates(updates, predictor_lr_scale)
    params = optax.apply_updates(state.params, updates)
    metrics = {**metrics, 'grad_norm': optax.tree.norm(grads)}
    ema = state.ema
    if ema is not None:
      if not ema_decay > 0:
        raise ValueError('the state keeps a moving average: pass its ema_decay (> 0)')
      ema = ema_update(ema, params, state.step, ema_decay)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                         ema=ema), metrics

  return train_step
