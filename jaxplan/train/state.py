"""Train state (a pytree: step, params, optimiser state, base RNG key), the optimiser, and
`build`: the model and a fresh state for a config (training and checkpoint loading share it)."""
import flax.struct
import jax
import jax.numpy as jnp
import optax

from jaxplan.data import pipeline
from jaxplan.model import PlanningModel


@flax.struct.dataclass
class TrainState:
  step: jax.Array         # [] int32, optimiser steps taken
  params: object          # nnx.State of the predictor (and control / weight MLPs)
  opt_state: object       # optax state
  key: jax.Array          # [2] uint32 raw base key; step k uses fold_in(key, k)
  ema: object = None      # exponential moving average of params (train.ema_decay > 0), or None


def eval_params(state: TrainState):
  """The parameters to evaluate: the moving average where the run keeps one, else the latest."""
  return state.params if state.ema is None else state.ema


def ema_update(ema, params, step, decay: float):
  """ema <- d * ema + (1 - d) * params with d = min(decay, (1 + step) / (10 + step)): the
  average warms up over the first steps, so it does not drag the initialisation along."""
  d = jnp.minimum(decay, (1.0 + step) / (10.0 + step))
  return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)


def learning_rate_schedule(cfg, num_steps: int, pretrain_steps: int = None):
  """Linear warm-up to cfg.learning_rate, then cosine decay to end_lr_factor * peak over all
  `num_steps`. With cfg.joint_learning_rate > 0 and a joint stage (pretrain_steps < num_steps)
  the joint stage runs on its own schedule instead: from step pretrain_steps, a linear warm-up
  over cfg.joint_warmup_steps to joint_learning_rate, then cosine decay to end_lr_factor * that
  peak at num_steps. The pre-training's schedule is the same either way (a joint-stage lever
  can start from another run's pre-training)."""
  warm = max(int(cfg.warmup_steps), 0)
  one = optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=cfg.learning_rate, warmup_steps=warm,
      decay_steps=max(num_steps, warm + 1), end_value=cfg.learning_rate * cfg.end_lr_factor)
  peak = float(cfg.joint_learning_rate)
  if peak <= 0 or pretrain_steps is None or pretrain_steps >= num_steps:
    return one
  joint_warm = max(int(cfg.joint_warmup_steps), 0)
  joint = optax.warmup_cosine_decay_schedule(
      init_value=0.0 if joint_warm else peak, peak_value=peak, warmup_steps=joint_warm,
      decay_steps=max(num_steps - pretrain_steps, joint_warm + 1),
      end_value=peak * cfg.end_lr_factor)
  return optax.join_schedules([one, joint], [pretrain_steps])


def make_optimizer(cfg, num_steps: int, pretrain_steps: int = None
                   ) -> optax.GradientTransformation:
  """Clip by global norm, then Adam on the warm-up + cosine schedule (paper: clip 5, lr 5e-4;
  `learning_rate_schedule`).

  On the parameters raveled into one vector (optax.flatten): the same update, but one fused
  elementwise program instead of ~10 operations per parameter array (a third of the joint
  step's operations were the optimiser's; tracing and compiling it took ~10 % longer)."""
  return optax.flatten(optax.chain(
      optax.clip_by_global_norm(cfg.clip_norm),
      optax.adam(learning_rate_schedule(cfg, num_steps, pretrain_steps))))


def create(params, tx: optax.GradientTransformation, seed: int, ema: bool = False) -> TrainState:
  return TrainState(step=jnp.int32(0), params=params, opt_state=tx.init(params),
                    key=jax.random.key_data(jax.random.key(seed)),
                    ema=jax.tree.map(jnp.copy, params) if ema else None)


def step_key(state: TrainState):
  """The RNG key of the current step: a pure function of (base key, step), so resume is exact."""
  return jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)


def resolve_steps(config, train_size: int):
  """(num_steps, pretrain_steps), from steps or from epochs over `train_size` samples (a joint
  step takes train.joint_batch_size samples)."""
  t = config.train
  if t.num_steps != -1:
    return int(t.num_steps), int(t.pretrain_steps)
  per_epoch = max(1, train_size // config.batch_size)
  joint_per_epoch = max(1, train_size // (config.batch_size
                                          * pipeline.batches_per_step(config, 'joint')))
  pretrain = int(round(t.pretrain_epochs * per_epoch))
  return pretrain + int(round((t.num_epochs - t.pretrain_epochs) * joint_per_epoch)), pretrain


def build(config, source, abstract: bool = False):
  """(model, fresh TrainState, optimiser, num_steps, pretrain_steps) for `config` and the
  training `source` (its first sample fixes the shapes). abstract: the state as
  ShapeDtypeStructs (a checkpoint's restore target; nothing initialised)."""
  num_steps, pretrain_steps = resolve_steps(config, len(source))
  example = pipeline.to_batch(pipeline.stack([source[0]]))
  model, params = PlanningModel.create(config, example, jax.random.key(config.seed),
                                       abstract=abstract)
  tx = make_optimizer(config.train, num_steps, pretrain_steps)
  fresh = lambda p: create(p, tx, config.seed, ema=config.train.ema_decay > 0)
  state = jax.eval_shape(fresh, params) if abstract else fresh(params)
  return model, state, tx, num_steps, pretrain_steps
