"""Orbax checkpoints of the train state plus the data-iterator state: the latest K and the best by
validation loss are kept; `restore` resumes exactly where the last finished save left off;
`load_trained` gives evaluation a trained run's model and parameters."""
import os
import sys
import threading

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies


class CheckpointError(RuntimeError):
  pass


def latest_step(directory: str) -> int:
  """The step of the newest finished checkpoint in `directory` (0 when it holds none or does not
  exist), read without creating or changing anything: orbax's own listing, which leaves out
  saves that never finished."""
  if not os.path.isdir(directory):
    return 0
  manager = ocp.CheckpointManager(os.path.abspath(directory),
                                  options=ocp.CheckpointManagerOptions(read_only=True))
  try:
    return manager.latest_step() or 0
  finally:
    manager.close()


class Checkpoints:
  def __init__(self, directory: str, keep: int, async_save: bool = True):
    self.directory = os.path.abspath(directory)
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

  @staticmethod
  def _silence_stragglers():
    """After a failed restore, orbax's reads still in flight finish on a closed asyncio loop
    and each prints 'RuntimeError: Event loop is closed' (hundreds of tracebacks that bury
    the one-line warning). Drops exactly those, for the rest of the process; every other
    exception still reaches the previous hooks."""
    if getattr(sys.excepthook, 'jaxplan_filter', False):
      return
    closed = lambda e: isinstance(e, RuntimeError) and str(e) == 'Event loop is closed'
    old_sys, old_thread, old_unraisable = sys.excepthook, threading.excepthook, sys.unraisablehook

    def sys_hook(kind, value, tb):
      if not closed(value):
        old_sys(kind, value, tb)

    def thread_hook(args):
      if not closed(args.exc_value):
        old_thread(args)
    def unraisable_hook(args):
      if not closed(args.exc_value):
        old_unraisable(args)
    sys_hook.jaxplan_filter = True
    sys.excepthook, threading.excepthook = sys_hook, thread_hook
    sys.unraisablehook = unraisable_hook

  def restore(self, abstract_state, step=None, quarantine: bool = False):
    """(state, data_state, step) of `step`, or by default of the newest intact checkpoint,
    shaped and sharded like `abstract_state` (a pytree of arrays or ShapeDtypeStructs).

    A damaged checkpoint (truncated data file, missing metadata) is skipped with a one-line
    warning naming its step; with `quarantine` (training, which will save that step again) its
    folder is renamed to <step>.damaged so it is never read again. No intact one:
    CheckpointError, one line."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    steps = [step] if step is not None else sorted(self.manager.all_steps(), reverse=True)
    damaged = []
    for s in steps:
      try:
        r = self.manager.restore(s, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
      except Exception as e:  # noqa: BLE001 (orbax raises many kinds for a damaged step)
        self._silence_stragglers()
        reason = ' '.join(str(e).split())[:160]
        damaged.append(s)
        print(f'warning: {self.directory}: checkpoint step {s} is damaged '
              f'({type(e).__name__}: {reason}); trying an older one', file=sys.stderr)
        if quarantine:
          os.replace(os.path.join(self.directory, str(s)),
                     os.path.join(self.directory, f'{s}.damaged'))
        continue
      if damaged and quarantine and hasattr(self.manager, 'reload'):
        self.manager.reload()
      return r.state, r.data, s
    raise CheckpointError(f'{self.directory}: no intact checkpoint (damaged steps: {damaged})')

  def wait(self):
    self.manager.wait_until_finished()

  def close(self):
    self.manager.close()


def load_trained(config, workdir: str, source, which: str = 'latest', step: int = None):
  """(model, params, step) of a trained run: its latest checkpoint (the end of training, the
  default: 'best' by validation loss can be a pre-training checkpoint whose control MLP and
  cost weights were never trained), 'best', or the checkpoint of `step` where one is given."""
  from jaxplan.train.loop import check_workdir_config
  from jaxplan.train.state import build, eval_params
  # a run trained with another model config would load into the same shapes and mean something
  # else (e.g. predictor.anchor): refuse, naming the keys
  check_workdir_config(config, workdir)
  model, state, _, _, _ = build(config, source, abstract=True)
  ckpt = Checkpoints(os.path.join(workdir, 'checkpoints'), config.train.keep_checkpoints, False)
  if ckpt.latest_step() is None:
    raise FileNotFoundError(f'{workdir}: no checkpoint to evaluate (train first: python train.py '
                            f'--config ... --workdir {workdir})')
  # 'best' falls back to the newest intact checkpoint for runs saved without metrics
  if step is None and which == 'best':
    step = ckpt.best_step()
  state, _, step = ckpt.restore(state, step)
  ckpt.close()
  return model, eval_params(state), step
