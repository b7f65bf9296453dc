"""End-to-end runs of train.py in subprocesses: exact resume after SIGKILL, multi-device
equivalence, clear errors for bad configs and missing data."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import orbax.checkpoint as ocp
import pytest

from tests.helpers import subprocess_env
from tests.train import tiny_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _train_cmd(workdir, cache, *extra):
  return [sys.executable, 'train.py', '--config', 'tests/train/tiny_config.py',
          '--workdir', str(workdir), f'--config.input.cache_dir={cache}', *extra]


def _env(xla_flags='', precise=False):
  return subprocess_env(xla_flags, precise)


def _params(workdir, step):
  tree = ocp.StandardCheckpointer().restore(os.path.join(workdir, 'checkpoints', str(step),
                                                         'state'))
  return tree


def _leaves(tree):
  import jax
  return [np.asarray(x) for x in jax.tree.leaves(tree)]


# The resume runs validate without the true-distribution metrics (their own programs, traced
# in each of the three processes; tests/data/test_redraws.py covers them in validation), and
# keep a moving average of the weights (train.ema_decay), which is part of the state.
RESUME_ARGS = ('--config.eval.true_draws=0', '--config.train.ema_decay=0.9')


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_identical(tiny, tiny_cache, tmp_path, capsys):
  """A run killed after its checkpoint at step 4 and resumed ends with the same state, bit for
  bit, as one that ran through: the weights, the optimiser and the moving average of the
  weights (which lags them, and which validation uses: the final metrics are equal too)."""
  full, cut = tmp_path / 'full', tmp_path / 'cut'
  # One run after the other: the first compiles every program, the others reuse them from the
  # suite's compilation cache (on 2 cores, two concurrent cold compiles take longer than both).
  r = subprocess.run(_train_cmd(full, tiny_cache, *RESUME_ARGS), cwd=ROOT, env=_env(),
                     capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-3000:]
  p_cut = subprocess.Popen(_train_cmd(cut, tiny_cache, *RESUME_ARGS), cwd=ROOT, env=_env(),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  first = cut / 'checkpoints' / '4'
  deadline = time.time() + 300
  while not first.is_dir() and p_cut.poll() is None and time.time() < deadline:
    time.sleep(0.05)
  assert first.is_dir(), 'no checkpoint at step 4 appeared'
  p_cut.send_signal(signal.SIGKILL)
  assert p_cut.wait() == -signal.SIGKILL
  assert not (cut / 'final_metrics.json').exists()            # it really was cut short
  r = subprocess.run(_train_cmd(cut, tiny_cache, *RESUME_ARGS), cwd=ROOT, env=_env(),
                     capture_output=True, text=True, timeout=600)
  assert r.returncode == 0, r.stderr[-3000:]
  assert 'resumed from' in r.stdout + r.stderr
  ta = _params(full, 12)
  a, b = _leaves(ta), _leaves(_params(cut, 12))
  assert len(a) == len(b) > 10
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  assert ta['ema'] is not None and len(_leaves(ta['ema'])) > 10
  lag = max(np.abs(x - y).max() for x, y in zip(_leaves(ta['ema']), _leaves(ta['params'])))
  assert lag > 1e-4
  fa = json.load(open(full / 'final_metrics.json'))
  fb = json.load(open(cut / 'final_metrics.json'))
  assert fa == fb
  # the resumed run drops what the killed one logged after its checkpoint: no step repeats
  import csv
  keys = lambda d: [tuple(r[:3]) for r in list(csv.reader(open(d / 'metrics.csv')))[1:]]
  assert len(set(keys(cut))) == len(keys(cut)) and set(keys(cut)) == set(keys(full))
  # re-running a finished run says so and leaves every file as it was; a run with another
  # model shape in the same workdir stops before writing, naming the key (both in-process: the
  # CLI's exit codes for these errors are test_bad_config_and_missing_data_are_clear_errors')
  from jaxplan.train.config_check import ConfigError
  from jaxplan.train.loop import train_and_evaluate
  before = {p: p.stat().st_mtime_ns for p in full.rglob('*') if p.is_file()}
  cfg = tiny_config.get_config()
  cfg.input.cache_dir = tiny_cache
  cfg.eval.true_draws, cfg.train.ema_decay = 0, 0.9
  # load_trained reads the moving average of the latest checkpoint, or of a step it is given
  from jaxplan.data import pipeline
  from jaxplan.train.checkpoint import load_trained
  src = pipeline.make_source(cfg, 'val', progress=False)
  for step, want in ((8, 8), (None, 12)):
    _, loaded, got = load_trained(cfg, str(full), src, step=step)
    assert got == want
    for x, y in zip(_leaves(loaded), _leaves(_params(full, want)['ema']), strict=True):
      np.testing.assert_array_equal(x, y)
  # the latest checkpoint validated again (loop.make_validation: bench/predictor_quality.py's
  # evaluate_of levers) scores what training's final validation scored: the same program, key
  # and windows
  from jaxplan.train.loop import make_validation
  model, loaded, _ = load_trained(cfg, str(full), src)
  revalidated = make_validation(cfg, model, src)(loaded)
  for k in ('min_ade', 'min_fde'):
    assert revalidated[k] == pytest.approx(fa[k], rel=1e-5), k
  # (the plan: Gauss-Newton iterations, which amplify any rounding difference)
  assert revalidated['plan_l2_5s'] == pytest.approx(fa['plan_l2_5s'], rel=1e-3)
  again, _ = train_and_evaluate(cfg, str(full), progress=True)
  assert 'finished at step 12' in capsys.readouterr().out
  assert json.loads(json.dumps(again)) == fa
  cfg.predictor.dim = 8
  with pytest.raises(ConfigError, match='config.predictor.dim 16 there, 8 now'):
    train_and_evaluate(cfg, str(full), progress=False)
  assert {p: p.stat().st_mtime_ns for p in full.rglob('*') if p.is_file()} == before
  assert (full / 'curves.png').stat().st_size > 1000 and (full / 'metrics.csv').exists()
  assert any(p.name.startswith('events') for p in (full / 'tensorboard').iterdir())


def test_joint_steps_of_a_doubled_batch_train_and_resume_on_the_same_data(tiny, tmp_path):
  """train.joint_batch_size = 2 x batch_size: the run trains through both stages and resumes
  in the joint stage; each joint step took two pipeline batches, so the checkpoints' data state
  reads 6 + 2 x 2 batches at step 8 and 6 + 2 x 6 at step 12 (6 pre-training steps)."""
  from jaxplan.train.loop import train_and_evaluate
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.eval.true_draws = 0
  cfg.train.joint_batch_size = 2 * cfg.batch_size
  assert (cfg.train.pretrain_steps, cfg.train.num_steps) == (6, 12)
  wd = tmp_path / 'run'
  train_and_evaluate(cfg, str(wd), progress=False, stop_after=8)
  assert not (wd / 'final_metrics.json').exists()
  final, _ = train_and_evaluate(cfg, str(wd), progress=False)
  assert final['step'] == 12 and np.isfinite(final['val_loss'])
  data = lambda step: json.loads((wd / 'checkpoints' / str(step) / 'data' / 'metadata').read_text())
  assert data(8) == {'next_index': 10} and data(12) == {'next_index': 18}


@pytest.mark.slow
def test_sharded_step_equals_single_device_step(tiny, tiny_cache):
  r = subprocess.run([sys.executable, 'tests/train/multidevice_check.py', tiny_cache], cwd=ROOT,
                     env=_env('--xla_force_host_platform_device_count=4', precise=True),
                     capture_output=True, text=True, timeout=600)
  assert r.returncode == 0, r.stderr[-3000:]
  out = json.loads(r.stdout.strip().splitlines()[-1])
  for stage, o in out.items():
    assert o['batch_shards'] == 4
    assert o['max_param_update'] > 1e-6                          # the step did something
    # float64 (see multidevice_check.py): only the order of operations differs, ~1e-16 per
    # operation. The joint terms pass through two damped Gauss-Newton solves (condition numbers
    # up to ~1e8) and the gradients through sums whose terms cancel, which amplify that to
    # ~1e-8 .. 1e-7 relative (measured here: cost 3e-8, gradient norm 5e-8, parameters 8e-7 of
    # the update). A sharding bug (a shard dropped, counted twice, a mean over the wrong size)
    # moves them by O(1 / shards) = 25 %. The bounds sit between: two orders above rounding,
    # four below a bug. In float32 the check needed 2-5 % (discrete choices flip on one ulp).
    for name, (one, four) in o['terms'].items():
      np.testing.assert_allclose(four, one, rtol=1e-5, atol=1e-9, err_msg=f'{stage} {name}')
    np.testing.assert_allclose(o['loss_4'], o['loss_1'], rtol=1e-5, err_msg=stage)
    assert o['max_param_diff'] <= 1e-4 * o['max_param_update'], (stage, o)
    assert o['dtype'] == 'float64'


def test_bad_config_and_missing_data_are_clear_errors(tiny_cache, tmp_path):
  r = subprocess.run(_train_cmd(tmp_path / 'w', tiny_cache, '--config.train.learning_rate=-1'),
                     cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
  assert r.returncode == 2 and 'config.train.learning_rate: must be > 0' in r.stderr
  assert 'Traceback' not in r.stderr
  r = subprocess.run(_train_cmd(tmp_path / 'w', tiny_cache, '--config.input.source=shards',
                                f'--config.input.train_dir={tmp_path}/missing',
                                f'--config.input.val_dir={tmp_path}/missing'),
                     cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
  assert r.returncode == 2 and 'missing' in r.stderr and 'does not exist' in r.stderr
  assert 'Traceback' not in r.stderr
  # a typo in a config override: one line naming the key and the suggestion, nothing written
  r = subprocess.run(_train_cmd(tmp_path / 'typo', tiny_cache, '--config.train.lerning_rate=1'),
                     cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2 and len(lines) == 1, r.stderr
  assert "unknown config key 'lerning_rate'" in lines[0] and 'learning_rate' in lines[0]
  assert not (tmp_path / 'typo').exists()


def test_distributed_is_initialised_for_several_processes_only():
  from jaxplan.train.sharding import initialize_distributed
  calls = []

  def fail():
    calls.append(1)
    raise ValueError('coordinator unreachable')
  assert initialize_distributed({}, fail) is False and not calls          # single process
  assert initialize_distributed({'SLURM_NTASKS': '1'}, fail) is False and not calls
  with pytest.raises(RuntimeError, match='multi-process launch.*coordinator unreachable'):
    initialize_distributed({'JAX_COORDINATOR_ADDRESS': '10.0.0.1:1234'}, fail)
  assert calls == [1]
  assert initialize_distributed({'SLURM_NTASKS': '4'}, lambda: None) is True


def test_config_errors_name_the_key(tiny):
  from configs import default
  from jaxplan.train.config_check import ConfigError, check_config
  c = default.get_config()
  with pytest.raises(AttributeError, match='lerning_rate'):
    c.train.lerning_rate = 1e-3                                  # locked: typos cannot pass
  for key, value, msg in (('batch_size', 0, 'batch_size'),
                          ('train.pretrain_steps', 10**6, 'train.pretrain_steps'),
                          ('train.clip_norm', 0.0, 'train.clip_norm'),
                          ('train.ema_decay', 1.0, 'train.ema_decay'),
                          ('input.source', 'tfds', 'input.source'),
                          ('planner.cvar_delta', 2.0, 'cvar_delta'),
                          ('planner.test.step_size', 0.0, 'planner.test'),
                          ('predictor.encoder', 'cnn', 'encoder'),
                          ('eval.true_draw_routes', ('kept', 'hidden'), 'true_draw_routes'),
                          ('train.ev_only', True, 'train.ev_only.*pretrain_steps'),
                          ('input.risk_share', 1.5, 'input.risk_share'),
                          ('input.risk_families', ('crossing', 'u_turn'), 'input.risk_families'),
                          ('data.conflict_distance', 3.0, 'predictor.lane_edge_types'),
                          ('data.conflict_distance', -1.0, 'data.conflict_distance'),
                          ('predictor.lane_edge_types', 7, 'lane_edge_types'),
                          ('train.joint_batch_size', 24, 'train.joint_batch_size'),
                          ('train.joint_batch_size', -16, 'train.joint_batch_size'),
                          ('train.joint_learning_rate', -1e-4, 'train.joint_learning_rate'),
                          ('train.joint_warmup_steps', -1, 'train.joint_warmup_steps'),
                          ('train.planner_grad_scale', 1.5, 'train.planner_grad_scale'),
                          ('train.joint_predictor_lr_scale', -0.1,
                           'train.joint_predictor_lr_scale'),
                          ('predictor.sampler_step_share', 1.5, 'sampler_step_share'),
                          ('eval.scored_agents', 11, 'eval.scored_agents.*data.num_agents = 10'),
                          ('eval.scored_agents', -1, 'eval.scored_agents')):
    c = default.get_config()
    node, leaf = c, key.split('.')
    for k in leaf[:-1]:
      node = node[k]
    node[leaf[-1]] = value
    with pytest.raises(ConfigError, match=msg):
      check_config(c, num_devices=1)
  c = default.get_config()
  c.input.risk_ps = (0.3, 1.2)
  with pytest.raises(ConfigError, match='input.risk_ps'):
    check_config(c, num_devices=1)
  c = default.get_config()              # training favours the DDIM steps validation must use
  c.predictor.sampler_step_share, c.eval.ddim_steps = 0.5, c.predictor.ddim_steps + 2
  with pytest.raises(ConfigError, match='eval.ddim_steps: must equal predictor.ddim_steps'):
    check_config(c, num_devices=1)
  c.eval.ddim_steps = c.predictor.ddim_steps
  check_config(c, num_devices=1)
  c = default.get_config()
  c.batch_size = 6
  with pytest.raises(ConfigError, match='divisible by the 4 devices'):
    check_config(c, num_devices=4)
  check_config(default.get_config(), num_devices=1)


def test_a_run_is_only_evaluated_or_resumed_with_its_own_model_config(tmp_path):
  """load_trained (every evaluation) checks the run's config.json like training does: a model
  key that changes what the parameters mean stops it, naming the key; a run saved before a key
  existed counts as that key's legacy value (predictor.anchor 'none'); sampling keys may change."""
  import copy
  from configs import default
  from jaxplan.train.checkpoint import load_trained
  from jaxplan.train.config_check import ConfigError
  from jaxplan.train.loop import check_workdir_config
  cfg = default.get_config()
  saved = json.loads(cfg.to_json())
  for k in ('anchor', 'loss_space', 'dt', 'precondition', 'sigma_data', 'temperature',
            'loss_weighting', 'snr_gamma', 'state_scale', 'input_scale', 'noise_draws',
            'mean_head'):                                        # (tuple-valued ones too)
    del saved['predictor'][k]                                    # a run from before these keys
  (tmp_path / 'config.json').write_text(json.dumps(saved))
  old = copy.deepcopy(cfg)
  with old.unlocked():
    old.predictor.anchor, old.predictor.loss_space = 'none', 'actions'
    old.predictor.noise_draws = 1                                # (configs/default.py draws 2)
    old.predictor.temperature = 0.5                              # sampling only: allowed
    old.predictor.oversample, old.predictor.reduce = 3, 'medoid'   # (so are these)
  check_workdir_config(old, str(tmp_path))
  with pytest.raises(ConfigError, match="config.predictor.anchor 'none' there, 'ctrv' now"):
    check_workdir_config(cfg, str(tmp_path))
  with pytest.raises(ConfigError, match='config.predictor.noise_draws 1 there, 2 now'):
    check_workdir_config(cfg, str(tmp_path))
  with pytest.raises(ConfigError, match='predictor.loss_space'):
    load_trained(cfg, str(tmp_path), source=None)               # before any checkpoint is read
  # predictor.ddim_steps is a sampling key, except for training on with sampler_step_share > 0
  # (it trains at those DDIM steps); an evaluation may sample at others
  for share in (0.0, 0.5):
    run = copy.deepcopy(cfg)
    run.predictor.sampler_step_share = share
    (tmp_path / 'config.json').write_text(run.to_json())
    other = copy.deepcopy(run)
    other.predictor.ddim_steps = run.predictor.ddim_steps + 1
    check_workdir_config(other, str(tmp_path))
    if share:
      with pytest.raises(ConfigError, match='config.predictor.ddim_steps'):
        check_workdir_config(other, str(tmp_path), training=True)
    else:
      check_workdir_config(other, str(tmp_path), training=True)
