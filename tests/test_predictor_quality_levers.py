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


def test_the_old_synthetic_config_is_a_lever(monkeypatch):
  """configs/synthetic.py before 2026-12-22 (the results files' runs): the graph encoder in the
  EV frame, 2000 + 1000 steps; then the relative-pose encoder in the agent frame, 3000 + 1000,
  then 4000 + 1000, all at batch 32; then batch 16, 8000 + 2000, on 500 scenes, then on 2000
  (each lever that measured one names the same config; every lever defined until 2026-12-24 is
  pinned to that one, SYNTHETIC_UNTIL_1224); then 11000 + 2000, the joint stage on its own
  schedule and a tenth of the planner's gradient into the predictor, which is
  joint_pre11k_jlr3e-4_pg0.1's config (every lever but the noise-draw ones keeps it,
  SYNTHETIC_UNTIL_NOISE4); then that with 4 noise draws and 6800 + 2000, which is
  joint_noise4_eq's config (every lever until 2026-12-24, night, keeps it,
  SYNTHETIC_UNTIL_PRE13600); then that with 13600 + 2000, which is joint_noise4_pre13600's
  config (every lever until 2026-12-25 keeps it, SYNTHETIC_UNTIL_EMA); then that validated with
  a moving average of the weights, which is joint_noise4_pre13600_ema's config (every lever
  until 2026-12-25, later, keeps it: SYNTHETIC_UNTIL_K3); then that sampled as the k-means
  centres of 3 M draws, which is joint_noise4_pre13600_ema_k3's config (every lever until
  2026-12-25, night, keeps it: SYNTHETIC_UNTIL_AGENTS16); the config as it is now: that
  observing 16 agents, scored on 10, which is joint_noise4_pre13600_ema_k3_agents16's config."""
  import bench.predictor_quality as pq
  now = lever_config('full', 'joint', 0)
  assert (now.predictor.encoder, now.predictor.residual_frame, now.batch_size,
          now.train.pretrain_steps, now.train.num_steps, now.train.warmup_steps,
          now.eval.ddim_steps, now.input.train_scenes, now.train.joint_learning_rate,
          now.train.planner_grad_scale) == ('graph_relative', 'agent', 16, 8000, 10000, 200, 5,
                                            2000, 0.0, 1.0)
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
  assert now.predictor.noise_draws == 1
  pg = lever_config('full', 'joint_pre11k_jlr3e-4_pg0.1', 0)   # the config until 4 noise draws
  assert (pg.predictor.noise_draws, pg.train.pretrain_steps, pg.train.num_steps,
          pg.train.joint_learning_rate, pg.train.joint_warmup_steps,
          pg.train.planner_grad_scale) == (1, 11000, 13000, 3e-4, 100, 0.1)
  eq = lever_config('full', 'joint_noise4_eq', 0)     # the config until 2026-12-24, night
  assert (eq.predictor.noise_draws, eq.train.pretrain_steps, eq.train.num_steps) == (4, 6800, 8800)
  assert lever_config('full', 'relative', 0).train.pretrain_steps == 8000   # its older pin wins
  with pg.unlocked():
    pg.predictor.noise_draws, pg.train.pretrain_steps, pg.train.num_steps = 4, 6800, 8800
    pg.train.eval_every = pg.train.checkpoint_every = 6800  # lever_config's: the pre-training's end
  assert pg.to_dict() == eq.to_dict()   # the two differ in nothing else
  pre = lever_config('full', 'joint_noise4_pre13600', 0)   # the config until 2026-12-25
  assert (pre.train.pretrain_steps, pre.train.num_steps, pre.train.ema_decay) == (13600, 15600, 0)
  with eq.unlocked():
    eq.train.pretrain_steps, eq.train.num_steps = 13600, 15600
    eq.train.eval_every = eq.train.checkpoint_every = 13600
  assert eq.to_dict() == pre.to_dict()   # the two differ in the steps alone
  monkeypatch.setattr(pq, 'PINNED', {})                     # the config as it is now
  current = lever_config('full', 'joint', 0)
  assert (current.predictor.noise_draws, current.train.pretrain_steps, current.train.num_steps,
          current.train.joint_learning_rate, current.train.joint_warmup_steps,
          current.train.planner_grad_scale, current.train.ema_decay,
          current.predictor.oversample, current.data.num_agents,
          current.eval.scored_agents) == (4, 13600, 15600, 3e-4, 100, 0.1, 0.999, 3, 16, 10)
  assert lever_config('full', 'joint_noise4_pre13600_ema_k3_agents16', 0).to_dict() == \
      current.to_dict()
  monkeypatch.undo()
  assert lever_config('full', 'joint_noise4_pre13600_ema_k3_agents16', 0).to_dict() == \
      current.to_dict()                                    # its own values win over the pin
  k3 = lever_config('full', 'joint_noise4_pre13600_ema_k3', 0)   # the config until 2026-12-25, night
  assert (k3.data.num_agents, k3.eval.scored_agents) == (10, 0)
  with k3.unlocked():
    k3.data.num_agents, k3.eval.scored_agents = 16, 10
  assert k3.to_dict() == current.to_dict()   # the two differ in the agents alone
  ema = lever_config('full', 'joint_noise4_pre13600_ema', 0)   # the config until 2026-12-25, later
  assert ema.predictor.oversample == 1
  with pre.unlocked():
    pre.train.ema_decay = 0.999
  assert pre.to_dict() == ema.to_dict()   # the two differ in the moving average alone
  with ema.unlocked():
    ema.predictor.oversample = 3
    ema.data.num_agents, ema.eval.scored_agents = 16, 10
  assert ema.to_dict() == current.to_dict()   # and these two in the sampler and the agents alone


def test_the_old_default_joint_stage_is_pinned_at_size_default(monkeypatch):
  """configs/default.py until 2026-12-24 ran the paper's joint stage (the one cosine, the
  planner's gradient in full): the levers measured on it keep it at size 'default'
  (DEFAULT_UNTIL_1224); the config as it is now is joint_jlr1e-3_pg0.1's, and the lever that
  changes only the gradient scale keeps the old schedule."""
  import bench.predictor_quality as pq
  old = lever_config('default', 'joint', 0)
  assert (old.train.joint_learning_rate, old.train.joint_warmup_steps,
          old.train.planner_grad_scale) == (0.0, 0, 1.0)
  pg = lever_config('default', 'joint_pg0.1', 0)
  assert (pg.train.joint_learning_rate, pg.train.planner_grad_scale) == (0.0, 0.1)
  assert lever_config('full', 'joint', 0).train.joint_learning_rate == 0.0  # its own pins
  monkeypatch.setattr(pq, 'PINNED_DEFAULT', {})
  now = lever_config('default', 'joint', 0)
  assert (now.train.joint_learning_rate, now.train.joint_warmup_steps,
          now.train.planner_grad_scale) == (1e-3, 30, 0.1)
  assert lever_config('default', 'joint_jlr1e-3_pg0.1', 0).to_dict() == now.to_dict()


def test_the_default_config_before_two_noise_draws_is_pinned(monkeypatch):
  """configs/default.py drew one (diffusion step, noise) per scene until 2026-12-24 (evening):
  joint_jlr1e-3_pg0.1 (its runs) keeps that at size 'default' (DEFAULT_UNTIL_NOISE2); the
  config as it is now is joint_noise2_same_steps's, and the two differ in the draws alone."""
  import bench.predictor_quality as pq
  old = lever_config('default', 'joint_jlr1e-3_pg0.1', 0)
  assert old.predictor.noise_draws == 1
  assert lever_config('default', 'joint', 0).predictor.noise_draws == 1
  now = lever_config('default', 'joint_noise2_same_steps', 0)
  monkeypatch.setattr(pq, 'PINNED_DEFAULT', {})
  current = lever_config('default', 'joint_jlr1e-3_pg0.1', 0)     # the config as it is now
  assert (current.predictor.noise_draws, current.train.pretrain_steps,
          current.train.num_steps) == (2, 1000, 1300)
  assert now.to_dict() == current.to_dict()
  with old.unlocked():
    old.predictor.noise_draws = 2
  assert old.to_dict() == current.to_dict()      # nothing else differs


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


def test_a_lever_observing_more_agents_is_scored_and_referenced_on_the_same_ones():
  """joint_noise4_pre13600_ema_k3_agents16 observes 16 agents and is scored on the 10 the config
  observes; its references (CTRV, the true-draw floors) are those of the config's 10 agents;
  eval.scored_agents at 0 (every lever before it) leaves a hash alone."""
  import bench.predictor_quality as pq
  base = lever_config('full', 'joint_noise4_pre13600_ema_k3', 0)
  cfg = lever_config('full', 'joint_noise4_pre13600_ema_k3_agents16', 0)
  assert (cfg.data.num_agents, cfg.eval.scored_agents) == (16, base.data.num_agents)
  ref = pq.reference_config(cfg)
  assert (ref.data.num_agents, ref.eval.scored_agents) == (base.data.num_agents, 0)
  assert cfg.data.num_agents == 16                           # the lever's own config untouched
  assert pq.reference_config(base) is base
  before = pq.run_hash(base)
  with base.unlocked():
    del base.eval['scored_agents']                         # as the runs before it were saved
  assert pq.run_hash(base) == before
  with base.unlocked():
    base.eval.scored_agents = 10
  assert pq.run_hash(base) != before


def test_where_a_run_keeps_checkpoints_leaves_its_hash_alone():
  """Joint levers now also keep the end of their pre-training (checkpoint_every); a resume is
  exact, so the saved runs (which kept only the end) are found again."""
  import bench.predictor_quality as pq
  cfg = lever_config('full', 'joint', 0)
  assert cfg.train.checkpoint_every == cfg.train.pretrain_steps
  before = pq.run_hash(cfg)
  with cfg.unlocked():
    cfg.train.checkpoint_every = cfg.train.num_steps
  assert pq.run_hash(cfg) == before


def test_only_joint_stage_levers_share_a_pretraining():
  import bench.predictor_quality as pq
  source = lever_config('full', 'joint_pre11k', 0)
  for lever, (_, values) in LEVERS.items():
    if values.get('pretrain_of'):
      # the levers on configs/default.py's joint stage start from `joint` at size 'default'
      size = 'default' if values['pretrain_of'] == pq.DEFAULT_PRE['pretrain_of'] else 'full'
      assert pq.same_pretraining(lever_config(size, lever, 0), lever_config(
          size, values['pretrain_of'], 0)), lever
  for key, value in (('train.learning_rate', 2e-3), ('train.num_steps', 14000),
                     ('input.train_scenes', 4000), ('predictor.dim', 96)):
    other = lever_config('full', 'joint_pre11k_nopred', 0)
    node, leaf = key.rsplit('.', 1)
    other[node][leaf] = value
    assert not pq.same_pretraining(other, source), key
  other = lever_config('full', 'joint_pre11k', 1)            # another seed
  assert not pq.same_pretraining(other, source)


def test_sampling_levers_train_as_their_source():
  """An `evaluate_of` lever validates its source's checkpoints with its own sampling: it must
  train exactly as the source does (same_training), which sampling and eval keys leave true and
  any training key breaks."""
  import bench.predictor_quality as pq
  sampled = [lv for lv, (_, v) in LEVERS.items() if v.get('evaluate_of')]
  assert {'joint_noise4_pre13600_ema_k3', 'joint_noise4_pre13600_ema_k5'} <= set(sampled)
  for lever in sampled:
    source = lever_config('full', LEVERS[lever][1]['evaluate_of'], 0)
    cfg = lever_config('full', lever, 0)
    assert cfg.predictor.oversample != source.predictor.oversample, lever
    assert pq.same_training(cfg, source), lever
  source = lever_config('full', 'joint_noise4_pre13600_ema', 0)
  for key, value in (('predictor.temperature', 0.8), ('predictor.reduce', 'medoid'),
                     ('eval.num_samples', 20), ('eval.ddim_steps', 3)):
    other = lever_config('full', 'joint_noise4_pre13600_ema_k3', 0)
    node, leaf = key.rsplit('.', 1)
    other[node][leaf] = value
    assert pq.same_training(other, source), key
  for key, value in (('train.learning_rate', 2e-3), ('predictor.noise_draws', 2),
                     ('train.ema_decay', 0.99), ('seed', 1)):
    other = lever_config('full', 'joint_noise4_pre13600_ema_k3', 0)
    node, leaf = key.rsplit('.', 1) if '.' in key else (None, key)
    (other[node] if node else other)[leaf] = value
    assert not pq.same_training(other, source), key


def test_a_joint_stage_lever_starts_from_the_shared_pretraining(tmp_path):
  """The source's checkpoint at the end of its pre-training and the metrics logged up to there
  are copied into the lever's run folder (where the training loop resumes from them); a lever
  whose pre-training differs is refused."""
  import bench.predictor_quality as pq
  cfg = lever_config('full', 'joint_pre11k_nopred', 0)
  src = tmp_path / 'full' / f"joint_pre11k-s0-{pq.run_hash(lever_config('full', 'joint_pre11k', 0))}"
  (src / 'checkpoints' / '11000' / 'state').mkdir(parents=True)
  (src / 'checkpoints' / '11000' / 'state' / 'blob').write_text('x')
  (src / 'checkpoints' / '13000').mkdir()
  (src / 'metrics.csv').write_text('step,split,name,value\n0,val,min_ade,3.0\n'
                                   '11000,val,min_ade,1.3\n11050,train,loss,0.4\n')
  wd = tmp_path / 'full' / 'lever'
  pq.start_from_pretraining('full', 'joint_pre11k', 0, str(tmp_path), cfg, str(wd))
  assert (wd / 'checkpoints' / '11000' / 'state' / 'blob').read_text() == 'x'
  assert not (wd / 'checkpoints' / '13000').exists()
  assert (wd / 'metrics.csv').read_text().splitlines() == [
      'step,split,name,value', '0,val,min_ade,3.0', '11000,val,min_ade,1.3']
  other = lever_config('full', 'joint_pre11k_nopred', 0)
  other.train.learning_rate = 2e-3
  with pytest.raises(ValueError, match='do not share a pre-training'):
    pq.start_from_pretraining('full', 'joint_pre11k', 0, str(tmp_path), other,
                              str(tmp_path / 'full' / 'other'))


def test_sampler_sweep_settings_parse_with_or_without_guidance():
  from bench.sampler_sweep import parse_setting
  assert parse_setting('5,0,1') == (5, 0.0, 1.0, 0.0)
  assert parse_setting('3,0.5,0.8,1.5') == (3, 0.5, 0.8, 1.5)
  with pytest.raises(ValueError, match="sampler setting '5,0'"):
    parse_setting('5,0')
