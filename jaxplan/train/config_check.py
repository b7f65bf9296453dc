"""Checks a training config before anything compiles; errors name the key."""
import jax

from jaxplan.data.risk import FAMILIES as RISK_FAMILIES
from jaxplan.model import SolverSettings, predictor_config
from jaxplan.planner import PlannerConfig

LOSS_TERMS = ('prediction', 'cost', 'planning', 'denoise')


class ConfigError(ValueError):
  pass


def _need(cond, key, msg, value):
  if not cond:
    raise ConfigError(f'config.{key}: {msg}, got {value!r}')


def check_config(config, num_devices: int = None):
  """Raises ConfigError naming the first bad key; returns the config unchanged."""
  n_dev = jax.device_count() if num_devices is None else num_devices
  b = config.batch_size
  _need(isinstance(b, int) and b > 0, 'batch_size', 'must be a positive integer', b)
  _need(b % n_dev == 0, 'batch_size', f'must be divisible by the {n_dev} devices', b)
  t = config.train
  jb = t.joint_batch_size
  _need(isinstance(jb, int) and jb >= 0 and jb % b == 0, 'train.joint_batch_size',
        f'must be 0 (batch_size) or a positive multiple of batch_size ({b}): each joint step '
        'takes joint_batch_size / batch_size batches of the pipeline', jb)
  if t.num_steps == -1:
    _need(t.num_epochs > 0, 'train.num_epochs', 'must be > 0 when train.num_steps is -1',
          t.num_epochs)
    _need(0 <= t.pretrain_epochs <= t.num_epochs, 'train.pretrain_epochs',
          'must be in [0, train.num_epochs]', t.pretrain_epochs)
  else:
    _need(t.num_steps > 0, 'train.num_steps', 'must be > 0 (or -1 to use train.num_epochs)',
          t.num_steps)
    _need(0 <= t.pretrain_steps <= t.num_steps, 'train.pretrain_steps',
          'must be in [0, train.num_steps]', t.pretrain_steps)
  if t.ev_only:
    same = (t.pretrain_steps == t.num_steps if t.num_steps != -1
            else t.pretrain_epochs == t.num_epochs)
    _need(same, 'train.ev_only', 'trains the EV imitation network (vanilla IL) without the '
          'joint stage: set train.pretrain_steps = train.num_steps (or the epochs alike)',
          t.ev_only)
  for k in ('learn_weights', 'include_ev', 'include_agents', 'planner_grad_to_agents',
            'planner_grad_to_ev', 'ev_only'):
    _need(isinstance(t[k], bool), f'train.{k}', 'must be True or False', t[k])
  _need(t.joint_sample_steps >= 0, 'train.joint_sample_steps', 'must be >= 0 (0: one step)',
        t.joint_sample_steps)
  _need(t.joint_samples >= 1, 'train.joint_samples', 'must be >= 1', t.joint_samples)
  _need(t.prediction_score in ('l1', 'energy'), 'train.prediction_score',
        "must be 'l1' (the paper's) or 'energy'", t.prediction_score)
  _need(t.prediction_score != 'energy' or t.joint_samples >= 2, 'train.prediction_score',
        "'energy' scores a set of samples: set train.joint_samples >= 2", t.prediction_score)
  _need(t.learning_rate > 0, 'train.learning_rate', 'must be > 0', t.learning_rate)
  _need(0 <= t.end_lr_factor <= 1, 'train.end_lr_factor', 'must be in [0, 1]', t.end_lr_factor)
  _need(t.warmup_steps >= 0, 'train.warmup_steps', 'must be >= 0', t.warmup_steps)
  _need(t.joint_learning_rate >= 0, 'train.joint_learning_rate',
        'must be >= 0 (0: the joint stage goes on down the one schedule)', t.joint_learning_rate)
  _need(0 <= t.joint_predictor_lr_scale <= 1, 'train.joint_predictor_lr_scale',
        'must be in [0, 1] (1: one rate for the whole model)', t.joint_predictor_lr_scale)
  _need(0 <= t.planner_grad_scale <= 1, 'train.planner_grad_scale',
        'must be in [0, 1] (1: the paper)', t.planner_grad_scale)
  _need(t.joint_warmup_steps >= 0, 'train.joint_warmup_steps', 'must be >= 0',
        t.joint_warmup_steps)
  _need(t.cost_scale > 0, 'train.cost_scale', 'must be > 0', t.cost_scale)
  _need(t.clip_norm > 0, 'train.clip_norm', 'must be > 0', t.clip_norm)
  _need(0 <= t.ema_decay < 1, 'train.ema_decay', 'must be in [0, 1) (0: no moving average)',
        t.ema_decay)
  for k in ('log_every', 'eval_every', 'checkpoint_every', 'keep_checkpoints'):
    _need(t[k] >= 1, f'train.{k}', 'must be >= 1', t[k])
  for k, v in t.loss_weights.items():
    _need(k in LOSS_TERMS, f'train.loss_weights.{k}', f'unknown loss term (known: {LOSS_TERMS})',
          k)
    _need(v >= 0, f'train.loss_weights.{k}', 'must be >= 0', v)
  i = config.input
  _need(i.read_threads >= 0, 'input.read_threads', 'must be >= 0', i.read_threads)
  _need(i.prefetch_batches >= 0, 'input.prefetch_batches', 'must be >= 0', i.prefetch_batches)
  _need(i.source in ('synthetic', 'shards'), 'input.source', 'must be "synthetic" or "shards"',
        i.source)
  if i.source == 'synthetic':
    _need(i.train_scenes > 0, 'input.train_scenes', 'must be > 0', i.train_scenes)
    _need(i.val_scenes > 0, 'input.val_scenes', 'must be > 0', i.val_scenes)
    _need(i.val_seed >= i.scene_seed + i.train_scenes or i.val_seed + i.val_scenes <= i.scene_seed,
          'input.val_seed', 'validation seeds overlap the training seeds', i.val_seed)
    share = i.risk_share
    _need(0.0 <= share <= 1.0, 'input.risk_share', 'must be in [0, 1]', share)
    ps, fams = tuple(i.risk_ps), tuple(i.risk_families)
    _need(len(ps) > 0 and all(0.0 <= p <= 1.0 for p in ps), 'input.risk_ps',
          'must be a non-empty list of probabilities in [0, 1]', ps)
    _need(len(fams) > 0 and all(f in RISK_FAMILIES for f in fams), 'input.risk_families',
          f'must be a non-empty list of risk families (known: {RISK_FAMILIES})', fams)
  else:
    _need(bool(i.train_dir), 'input.train_dir', 'is required when input.source is "shards"',
          i.train_dir)
    _need(bool(i.val_dir), 'input.val_dir', 'is required when input.source is "shards"', i.val_dir)
  e = config.eval
  _need(e.batch_size > 0, 'eval.batch_size', 'must be > 0', e.batch_size)
  cl = e.closed_loop
  _need(cl.get('source', 'synthetic') in ('synthetic', 'risk', 'womd', 'av2'),
        'eval.closed_loop.source', "must be 'synthetic', 'risk', 'womd' or 'av2'",
        cl.get('source'))
  if cl.get('source') == 'risk':
    from jaxplan.data.risk import FAMILIES
    _need(cl.risk.family in FAMILIES, 'eval.closed_loop.risk.family', f'must be one of '
          f'{FAMILIES}', cl.risk.family)
    _need(0 <= cl.risk.p <= 1, 'eval.closed_loop.risk.p', 'must be in [0, 1]', cl.risk.p)
  _need(cl.get('source', 'synthetic') in ('synthetic', 'risk') or bool(cl.get('input')),
        'eval.closed_loop.input', 'a glob of raw scenarios is required for a real source '
        '(evaluate.py --input)', cl.get('input'))
  _need(cl.get('gifs', 0) >= 0, 'eval.closed_loop.gifs', 'must be >= 0', cl.get('gifs'))
  _need(e.num_samples >= 1, 'eval.num_samples', 'must be >= 1', e.num_samples)
  _need(0 <= e.get('scored_agents', 0) <= config.data.num_agents, 'eval.scored_agents',
        f'must be in [0, data.num_agents = {config.data.num_agents}] (0: every agent)',
        e.get('scored_agents', 0))
  _need(e.ddim_steps >= 1, 'eval.ddim_steps', 'must be >= 1', e.ddim_steps)
  share = config.predictor.get('sampler_step_share', 0.0)
  _need(not share > 0 or e.ddim_steps == config.predictor.ddim_steps, 'eval.ddim_steps',
        f'must equal predictor.ddim_steps ({config.predictor.ddim_steps}) with '
        f'predictor.sampler_step_share {share}: training favours those DDIM steps',
        e.ddim_steps)
  _need(e.get('true_draws', 0) == 0 or e.true_draws >= 2, 'eval.true_draws',
        'must be 0 (off) or >= 2', e.get('true_draws', 0))
  from jaxplan.data.redraws import ROUTES
  routes = tuple(e.get('true_draw_routes', ('kept',)))
  _need(len(routes) > 0 and len(set(routes)) == len(routes) and set(routes) <= set(ROUTES),
        'eval.true_draw_routes', f'must be distinct entries of {ROUTES}', routes)
  if config.predictor.get('kind', 'diffusion') == 'gameformer':
    modes = config.predictor.gameformer.modes
    _need(e.num_samples <= modes, 'eval.num_samples', f'a GameFormer predicts '
          f'predictor.gameformer.modes = {modes} joint modes: ask for at most that many '
          '(configs/gameformer.py sets it)', e.num_samples)
    _need(t.joint_samples <= modes, 'train.joint_samples', f'at most predictor.gameformer.modes '
          f'= {modes} for a GameFormer', t.joint_samples)
    _need(t.ev_only is False, 'train.ev_only', 'is the diffusion vanilla-IL network, not a '
          'GameFormer option', t.ev_only)
  conflict = config.data.get('conflict_distance', 0.0)
  _need(conflict >= 0, 'data.conflict_distance', 'must be >= 0 (0: no conflict edges)', conflict)
  if conflict > 0 and config.predictor.get('kind', 'diffusion') == 'diffusion':
    _need(config.predictor.get('lane_edge_types', 5) >= 6, 'predictor.lane_edge_types',
          'must be 6 to read the conflict edges that data.conflict_distance > 0 adds (else the '
          'graph attention would drop them)', config.predictor.get('lane_edge_types', 5))
  for name, fn in (('predictor', lambda: predictor_config(config.predictor)),
                   ('planner', lambda: PlannerConfig.from_config(config.planner)),
                   ('planner.train', lambda: SolverSettings.from_config(config.planner.train)),
                   ('planner.test', lambda: SolverSettings.from_config(config.planner.test))):
    try:
      fn()
    except (ValueError, TypeError) as err:
      raise ConfigError(f'config.{name}: {err}') from None
  return config
