"""`train_and_evaluate(config, workdir)`: the whole training run (Flax-examples style).

Stage 1 pre-trains the diffusion predictor alone for `train.pretrain_steps`; stage 2 trains
predictor, control initialiser and cost weights jointly through the planner. Validation (minADE /
minFDE over M DDIM samples, planning L2 of the test-setting planner) runs at step 0, every
`train.eval_every` steps and at the end; checkpoints every `train.checkpoint_every` steps and at
the end. A workdir with a checkpoint resumes from it exactly (train state, RNG, data iterator).
"""
import concurrent.futures
import functools
import json
import os
import time

import jax
import numpy as np
from tqdm import tqdm

from jaxplan.data import pipeline
from jaxplan.eval import baselines, distribution, open_loop
from jaxplan.train import sharding
from jaxplan.train.checkpoint import Checkpoints
from jaxplan.train.config_check import ConfigError, check_config
from jaxplan.train.logger import MetricLogger, plot_curves
from jaxplan.train.state import build, eval_params
from jaxplan.train.step import make_train_step


def joint_options(config) -> dict:
  t = config.train
  return dict(include_ev=bool(t.include_ev), include_agents=bool(t.include_agents),
              planner_grad_to_agents=bool(t.planner_grad_to_agents),
              planner_grad_to_ev=bool(t.planner_grad_to_ev), ev_only=bool(t.ev_only),
              joint_samples=int(t.joint_samples), prediction_score=str(t.prediction_score),
              joint_sample_steps=int(t.joint_sample_steps),
              planner_grad_scale=float(t.planner_grad_scale))


def validate(eval_fn, params, source, config, key, truth=()):
  """Mean validation metrics over the whole val split (or eval.max_batches batches); with
  truth = [(prefix, fn, Redraws)] (synthetic data, `true_draws`) also the predicted-vs-true
  distribution metrics (`jaxplan.eval.distribution`) against each kind of draw, prefixed."""
  out = open_loop.aggregate(open_loop.run_split(eval_fn, params, source, config.eval.batch_size,
                                                key, config.eval.max_batches))
  for prefix, fn, red in truth or ():
    # the same key for every kind: the same M samples scored against each
    means = open_loop.aggregate(distribution.run_split(fn, params, source, red,
                                                       jax.random.fold_in(key, 1),
                                                       config.eval.batch_size))
    means['diversity_ratio'] = distribution.diversity_ratio(means)
    out.update({prefix + k: v for k, v in means.items()})
  return out


def true_draws(config, model, source, progress: bool = False) -> list:
  """[(metric prefix, fn, Redraws)] for `validate`, one per config.eval.true_draw_routes, on
  synthetic data with config.eval.true_draws > 0; else []."""
  e = config.eval
  if config.input.source != 'synthetic' or e.true_draws <= 0:
    return []
  from jaxplan.data import redraws
  fn = distribution.make_evaluate_fn(model, e.num_samples, e.ddim_steps,
                                     e.get('scored_agents', 0))
  out = []
  for routes in e.get('true_draw_routes', ('kept',)):
    red = redraws.val_redraws(config, source, routes, progress)
    out.append((distribution.PREFIX[routes], fn, red))
  return out


def make_validation(config, model, source, progress: bool = False):
  """params -> `validate`'s metrics, as training validates: the same evaluation function
  (`ours` planning against M samples), key and true draws, so that a kept checkpoint validated
  again (e.g. sampled otherwise: SAMPLING_KEYS) is scored on the same terms."""
  eval_fn = open_loop.make_evaluate_fn(model, config.eval.num_samples, config.eval.ddim_steps,
                                       baselines.primary_method(model),
                                       config.eval.get('scored_agents', 0))
  key = jax.random.key(config.seed + 1)
  truth = true_draws(config, model, source, progress)
  return lambda params: validate(eval_fn, params, source, config, key, truth)


# Keys whose change makes a workdir's checkpoints another model (parameter shapes, the data's
# shapes, what the weights mean): a run in that workdir with other values stops before writing.
SHAPE_KEYS = ('predictor', 'data', 'planner.terms', 'planner.key_times', 'train.learn_weights',
              'train.ev_only', 'seed')
# predictor keys that only change how a trained model is sampled: free to change between runs
SAMPLING_KEYS = ('predictor.temperature', 'predictor.guidance', 'predictor.eta',
                 'predictor.ddim_steps', 'predictor.num_samples', 'predictor.clip',
                 'predictor.oversample', 'predictor.reduce', 'predictor.reduce_iters')
# keys added after runs were saved without them: the value that reproduces such a run
LEGACY_DEFAULTS = {'predictor.anchor': 'none', 'predictor.loss_space': 'actions',
                   'predictor.precondition': False, 'predictor.sigma_data': 0.5,
                   'predictor.dt': 0.1, 'predictor.loss_weighting': 'uniform',
                   'predictor.snr_gamma': 5.0, 'predictor.denoiser': 'joint',
                   'predictor.skip_connection': False, 'predictor.sample_space': 'actions',
                   'predictor.state_scale': (6.0, 6.0, 0.5, 2.5, 2.5),
                   'predictor.state_scale_power': 1.0, 'predictor.residual_frame': 'ev',
                   'predictor.noise_draws': 1, 'predictor.input_scale': (1.0, 1.0),
                   'predictor.mean_head': False, 'predictor.mean_head_weight': 1.0,
                   'predictor.lane_edge_types': 5, 'data.conflict_distance': 0.0,
                   'train.joint_batch_size': 0, 'predictor.cond_dropout': 0.0,
                   'predictor.guidance': 0.0, 'train.joint_learning_rate': 0.0,
                   'train.joint_warmup_steps': 0, 'train.planner_grad_scale': 1.0,
                   'train.joint_predictor_lr_scale': 1.0, 'predictor.sampler_step_share': 0.0,
                   'predictor.oversample': 1, 'predictor.reduce': 'mean',
                   'predictor.reduce_iters': 10, 'eval.scored_agents': 0}


def _flat(d, prefix=''):
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flat(v, f'{prefix}{k}.'))
    else:
      out[f'{prefix}{k}'] = v
  return out


def check_workdir_config(config, workdir: str, training: bool = False):
  """Raises ConfigError naming every shape-relevant key (SHAPE_KEYS) whose value differs from the
  config.json a previous run left in `workdir` (training, and evaluation: `load_trained`); other
  keys (train.num_steps, logging, eval, how the predictor is sampled) may change when a run is
  continued or evaluated. A key either config lacks counts as its LEGACY_DEFAULTS value.
  training: the check of a run that goes on training there (predictor.ddim_steps then counts
  when predictor.sampler_step_share > 0)."""
  path = os.path.join(workdir, 'config.json')
  if not os.path.exists(path):
    return
  legacy = json.loads(json.dumps(LEGACY_DEFAULTS))      # as config.json holds them: tuples -> lists
  with open(path) as f:
    old = {**legacy, **_flat(json.load(f))}
  new = {**legacy, **_flat(json.loads(config.to_json()))}
  # a training run with predictor.sampler_step_share > 0 trains at predictor.ddim_steps' steps:
  # it continues only with those (an evaluation may sample at others)
  trains = ({'predictor.ddim_steps'} if training and new.get('predictor.sampler_step_share', 0)
            else set())
  relevant = lambda k: (any(k == p or k.startswith(p + '.') for p in SHAPE_KEYS)
                        and (k not in SAMPLING_KEYS or k in trains))
  diff = sorted(k for k in set(old) | set(new) if relevant(k) and old.get(k) != new.get(k))
  if diff:
    raise ConfigError(f'{workdir} holds a run with another config: '
                      + ', '.join(f'config.{k} {old.get(k)!r} there, {new.get(k)!r} now'
                                  for k in diff)
                      + ' (use another --workdir)')


class NonFiniteError(FloatingPointError):
  pass


def check_finite(step: int, metrics: dict, batch_files=None):
  """Stops a run whose loss or gradient norm is not finite (NaN data, a diverging step), naming
  the step, every loss term and the batch's source files; the state of that step is never
  checkpointed. metrics: the step's metrics (device arrays or numbers); batch_files: optional
  callable step -> list of 'file: samples [...]' (see `pipeline.batch_files`)."""
  metrics = jax.device_get(metrics)
  if all(np.isfinite(float(metrics[k])) for k in ('loss', 'grad_norm') if k in metrics):
    return
  terms = ', '.join(f'{k} {float(v):.4g}' for k, v in sorted(metrics.items()))
  files = '; '.join(batch_files(step)) if batch_files is not None else 'unknown'
  raise NonFiniteError(f'step {step}: non-finite loss or gradient ({terms}); stopped, this '
                       f'step is not checkpointed; its batch came from {files} (the shards are '
                       'checked when opened: look for a diverging configuration)')


def compile_ahead(fn, *args):
  """Starts compiling the jitted `fn` for arguments shaped and sharded like `args` (arrays) in a
  thread; returns a future of its `Compiled`. XLA compiles without holding the GIL, so the
  caller's work goes on meanwhile, and a later `fn(*args)` call finds the compiled program
  in jit's cache (training compiles the joint step, ~45 s on 2 CPU cores, during pre-training)."""
  spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), args)
  pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix='compile_ahead')
  future = pool.submit(lambda: fn.lower(*spec).compile())
  pool.shutdown(wait=False)
  return future


def train_and_evaluate(config, workdir: str, progress: bool = True, stop_after: int = None):
  """Trains per `config` in `workdir`; returns the final validation metrics (dict).

  stop_after: optional step at which to return early (tests of resume); the run is otherwise
  unchanged, so resuming it later ends where an uninterrupted run would.
  """
  check_config(config)
  lead = jax.process_index() == 0
  check_workdir_config(config, workdir, training=True)   # before anything is written
  mesh = sharding.make_mesh()
  train_src = pipeline.make_source(config, 'train', progress=progress and lead)
  val_src = pipeline.make_source(config, 'val', progress=progress and lead)
  model, state, tx, num_steps, pretrain_steps = build(config, train_src)
  it = pipeline.train_iterator(train_src, config)
  files_of = functools.partial(pipeline.batch_files, train_src, config,
                               pretrain_steps=pretrain_steps)

  ckpt_dir = os.path.join(workdir, 'checkpoints')
  final_path = os.path.join(workdir, 'final_metrics.json')
  start = 0
  if os.path.isdir(ckpt_dir):
    ckpt = Checkpoints(ckpt_dir, config.train.keep_checkpoints, False)
    latest = ckpt.latest_step()
    if latest is not None and latest >= num_steps and os.path.exists(final_path):
      with open(final_path) as f:
        final = json.load(f)
      state, _, _ = ckpt.restore(state)
      ckpt.close()
      if lead and progress:
        print(f'{workdir}: finished at step {latest}; nothing to do and nothing written (to '
              f'train on, raise --config.train.num_steps above {latest})')
      return final, (model, state)
    ckpt.close()
  os.makedirs(workdir, exist_ok=True)
  if lead:
    with open(os.path.join(workdir, 'config.json'), 'w') as f:
      f.write(config.to_json(indent=1))
  ckpt = Checkpoints(ckpt_dir, config.train.keep_checkpoints, config.train.async_checkpoints)
  if ckpt.latest_step() is not None:
    state, data_state, _ = ckpt.restore(state, quarantine=True)
    it.set_state(data_state)
    start = int(state.step)
    if lead and progress:
      print(f'resumed from {workdir} at step {start}')
  state = sharding.replicate(state, mesh)

  steps = {s: jax.jit(make_train_step(model, tx, s, dict(config.train.loss_weights),
                                      config.train.cost_scale, config.train.ema_decay,
                                      predictor_lr_scale=float(
                                          config.train.joint_predictor_lr_scale),
                                      **joint_options(config)),
                      donate_argnums=0) for s in ('pretrain', 'joint')}
  validation = make_validation(config, model, val_src, progress and lead)
  # a run restarting at step s logs steps > s (and step 0 when s = 0) again
  log = MetricLogger(workdir, enabled=lead, resume_step=start if start else -1)
  val = {}
  if start == 0:
    val = validation(eval_params(state))
    log.write(0, 'val', val)
  bar = tqdm(total=num_steps, initial=start, desc='train', disable=not (progress and lead),
             unit='step')
  t_last, n_last = time.perf_counter(), start
  step = start
  pending = None
  joint_ahead = None           # the joint step compiling in a thread during pre-training
  while step < num_steps:
    stage = 'pretrain' if step < pretrain_steps else 'joint'
    batch = sharding.shard_batch(pipeline.next_batch(it, config, stage), mesh)
    if stage == 'joint' and joint_ahead is not None:
      joint_ahead.result()      # compiled (or raises what compiling raised)
      joint_ahead = None
    state, metrics = steps[stage](state, batch)
    if (stage == 'pretrain' and joint_ahead is None and pretrain_steps < num_steps
        and (stop_after is None or stop_after > pretrain_steps)):   # this call reaches it
      k = pipeline.batches_per_step(config, 'joint')      # its batch: k pipeline batches
      joint_ahead = compile_ahead(steps['joint'], state, batch if k == 1 else jax.tree.map(
          lambda x: jax.ShapeDtypeStruct((k * x.shape[0],) + x.shape[1:], x.dtype,
                                         sharding=x.sharding), batch))
    if pending is not None:   # the previous step's loss, read while this step runs (no stall)
      check_finite(*pending, batch_files=files_of)
    step += 1
    pending = (step, metrics)
    bar.update()
    if step % config.train.log_every == 0 or step == num_steps:
      m = {k: float(v) for k, v in jax.device_get(metrics).items()}
      now = time.perf_counter()
      m['steps_per_s'] = (step - n_last) / max(now - t_last, 1e-9)
      m['joint'] = float(stage == 'joint')
      t_last, n_last = now, step
      log.write(step, 'train', m)
      bar.set_postfix(stage=stage, loss=f"{m['loss']:.3f}", sps=f"{m['steps_per_s']:.1f}")
    evaluate_now = step % config.train.eval_every == 0 or step == num_steps
    if evaluate_now or step % config.train.checkpoint_every == 0:
      check_finite(step, metrics, files_of)         # never validate or save a non-finite step
    if evaluate_now:
      val = validation(eval_params(state))
      log.write(step, 'val', val)
      bar.write(f'step {step}: ' + ', '.join(f'{k} {v:.3f}' for k, v in val.items()))
    if step % config.train.checkpoint_every == 0 or step == num_steps:
      ckpt.save(step, state, it.get_state(), val.get('val_loss', float('inf')))
    if stop_after is not None and step >= stop_after:
      break
  bar.close()
  if joint_ahead is not None:   # stopped before the joint stage: no compile left running
    joint_ahead.result()
  ckpt.wait()
  ckpt.close()
  log.close()
  if lead and step == num_steps:
    plot_curves(os.path.join(workdir, 'metrics.csv'), os.path.join(workdir, 'curves.png'))
    with open(os.path.join(workdir, 'final_metrics.json'), 'w') as f:
      json.dump({'step': step, **val}, f, indent=1)
  return {'step': step, **val}, (model, state)
