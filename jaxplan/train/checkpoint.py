"""Orbax checkpoints of the train state plus the data-iterator state: the latest K and the best by
validation loss are kept; `restore` resumes exactly where the last finished save left off;
`load_trained` gives evaluation a trained run's model and parameters."""
import os

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies


class Checkpoints:
  def __init__(self, directory: str, keep: int, async_save: bool = True):
    options = ocp.CheckpointManagerOptions(
        enable_async_checkpointing=async_save,
        best_fn=lambda m: m['val_loss'], best_mode='min',
        preservation_policy=policies.AnyPreservationPolicy([
            policies.LatestN(keep),
            policies.BestN(get_metric_fn=lambda m: m['val_loss'], reverse=True, n=1,  # BestN: reverse=True keeps the lowest,
                           keep_checkpoints_without_metrics=False)]))
    self.manager = ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                         item_names=('state', 'data'))

  def latest_step(self):
    return self.manager.latest_step()

  def best_step(self):
    return self.manager.best_step()

  def save(self, step: int, state, data_state: dict, val_loss: float):
    self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                    data=ocp.args.JsonSave(data_state)),
                      metrics={'val_loss': float(val_loss)})

  def restore(self, abstract_state, step=None):
    """(state, data_state) of `step` (default: the latest), shaped and sharded like
    `abstract_state` (a pytree of arrays or ShapeDtypeStructs)."""
    step = self.latest_step() if step is None else step
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    r = self.manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
    return r.state, r.data

  def wait(self):
    self.manager.wait_until_finished()

  def close(self):
    self.manager.close()


def load_trained(config, workdir: str, source, which: str = 'latest'):
  """(model, params, step) of a trained run: its latest checkpoint (the end of training, the
  default: 'best' by validation loss can be a pre-training checkpoint whose control MLP and
  cost weights were never trained) or 'best'."""
  from jaxplan.train.state import build
  model, state, _, _, _ = build(config, source)
  ckpt = Checkpoints(os.path.join(workdir, 'checkpoints'), config.train.keep_checkpoints, False)
  step = ckpt.best_step() if which == 'best' else None
  step = ckpt.latest_step() if step is None else step      # runs saved without metrics
  if step is None:
    raise FileNotFoundError(f'{workdir}: no checkpoint to evaluate (train first: python train.py '
                            f'--config ... --workdir {workdir})')
  state, _ = ckpt.restore(state, step)
  ckpt.close()
  return model, state.params, step
