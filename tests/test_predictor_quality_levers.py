import pytest

from bench.predictor_quality import LEVERS, lever_config
from jaxplan.train.config_check import check_config


@pytest.mark.parametrize('size', ['default', 'full'])
def test_every_lever_builds_a_valid_config(size):
  for lever in LEVERS:
    c = lever_config(size, lever, 1)
    check_config(c, num_devices=1)
    assert (c.seed, c.input.shuffle_seed) == (1, 1)
    joint = LEVERS[lever][1].get('joint', False)
    assert (c.train.num_steps > c.train.pretrain_steps) == joint, lever


def test_the_old_synthetic_config_is_a_lever():
  """configs/synthetic.py before 2026-12-22 (the results files' runs): the graph encoder in the
  EV frame, 2000 + 1000 steps; then the relative-pose encoder in the agent frame, 3000 + 1000,
  then 4000 + 1000, all at batch 32; then batch 16, 8000 + 2000, on 500 scenes; the config as
  it is now: the same on 2000 scenes (each lever that measured one names the same config)."""
  now = lever_config('full', 'joint', 0)
  assert (now.predictor.encoder, now.predictor.residual_frame, now.batch_size,
          now.train.pretrain_steps, now.train.num_steps, now.train.warmup_steps,
          now.eval.ddim_steps, now.input.train_scenes) == ('graph_relative', 'agent', 16, 8000,
                                                           10000, 200, 5, 2000)
  assert lever_config('full', 'joint_data4x', 0).to_dict() == now.to_dict()
  b16 = lever_config('full', 'joint_b16', 0)
  assert b16.input.train_scenes == 500
  with b16.unlocked():
    b16.input.train_scenes = 2000
  assert b16.to_dict() == now.to_dict()
  b32 = lever_config('full', 'joint_relative_af_long2x', 0)
  assert (b32.batch_size, b32.train.pretrain_steps, b32.train.num_steps,
          b32.train.warmup_steps) == (32, 4000, 5000, 100)
  before = lever_config('full', 'joint_relative_af_long', 0)
  assert (before.predictor.encoder, before.predictor.residual_frame, before.batch_size,
          before.train.pretrain_steps, before.train.num_steps) == ('graph_relative', 'agent', 32,
                                                                   3000, 4000)
  old = lever_config('full', 'joint_graph_ev', 0)
  assert (old.predictor.encoder, old.batch_size, old.train.pretrain_steps) == ('graph', 32, 2000)


def test_a_run_on_another_generator_is_not_reused(monkeypatch):
  """The run folder's hash covers the synthetic generator's code, not only the config."""
  import bench.predictor_quality as pq
  cfg = lever_config('full', 'joint', 0)
  before = pq.run_hash(cfg)
  assert pq.run_hash(cfg) == before
  monkeypatch.setattr(pq, 'source_digest', lambda: 'another generator')
  assert pq.run_hash(cfg) != before


def test_keys_added_since_runs_were_saved_leave_their_hash_alone():
  """A key added later (train.joint_batch_size) at the value the saved runs trained with
  hashes as if it were absent, so those runs are found again; another value is another run."""
  import bench.predictor_quality as pq
  cfg = lever_config('full', 'joint', 0)
  before = pq.run_hash(cfg)
  with cfg.unlocked():
    del cfg.train['joint_batch_size']
  assert pq.run_hash(cfg) == before
  with cfg.unlocked():
    cfg.train.joint_batch_size = 64
  assert pq.run_hash(cfg) != before


def test_sampler_sweep_settings_parse_with_or_without_guidance():
  from bench.sampler_sweep import parse_setting
  assert parse_setting('5,0,1') == (5, 0.0, 1.0, 0.0)
  assert parse_setting('3,0.5,0.8,1.5') == (3, 0.5, 0.8, 1.5)
  with pytest.raises(ValueError, match="sampler setting '5,0'"):
    parse_setting('5,0')
