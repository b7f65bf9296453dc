"""Open-loop evaluation: M predicted joint futures (DDIM), the planner in its test setting, metrics
per sample. `evaluate_batch` is jitted once per model and reused for every batch of a split.
"""
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.eval import metrics as M
from jaxplan.model import PlanningModel


def evaluate_batch(model: PlanningModel, params, batch, key, *, num_samples: int,
                   ddim_steps: int):
  """Per-sample metrics of one batch: dict name -> [B] (floats), plus '<name>_valid' masks."""
  net = model.net
  enc = net.encode(params, batch)
  actions = net.sample(params, enc, key, num_samples=num_samples, num_steps=ddim_steps)
  res, states = model.plan(params, batch, actions, model.test)
  sa_valid = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
  ade, fde, pv = M.min_ade_fde(states[:, :, 1:, :, :2], batch.future[:, 1:, :, :2], sa_valid)
  out = {'min_ade': ade, 'min_ade_valid': pv, 'min_fde': fde, 'min_fde_valid': pv}
  for k, (v, ok) in M.planning_l2(res.states[..., :2], batch.future[:, 0, :, :2],
                                  batch.future_valid[:, 0]).items():
    out[f'plan_l2_{k}'] = v
    out[f'plan_l2_{k}_valid'] = ok
  out['val_loss'] = out['min_ade'] + out['plan_l2_mean']
  out['val_loss_valid'] = pv & out['plan_l2_mean_valid']
  out['converged'] = res.converged.astype(jnp.float32)
  out['converged_valid'] = jnp.ones_like(pv)
  return out


def make_evaluate_fn(model: PlanningModel, num_samples: int, ddim_steps: int):
  return jax.jit(lambda params, batch, key: evaluate_batch(
      model, params, batch, key, num_samples=num_samples, ddim_steps=ddim_steps))


def aggregate(per_sample: list) -> dict:
  """Means over valid samples of a list of per-batch outputs (each with a 'row_valid' mask)."""
  names = [k for k in per_sample[0] if not k.endswith('_valid') and k != 'row']
  out = {}
  for k in names:
    v = np.concatenate([np.asarray(p[k]) for p in per_sample])
    ok = np.concatenate([np.asarray(p[k + '_valid']) & np.asarray(p['row_valid'])
                         for p in per_sample])
    out[k] = float(v[ok].mean()) if ok.any() else float('nan')
  return out
