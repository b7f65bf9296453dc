"""A tiny training config for tests: python train.py --config tests/train/tiny_config.py ..."""
from configs import default


def get_config():
  c = default.get_config()
  c.batch_size = 2
  c.predictor.dim = 16
  c.predictor.heads = 2
  c.predictor.gat_layers = 1
  c.predictor.denoiser_layers = 1
  c.predictor.num_samples = 2
  c.input.train_scenes = 3
  c.input.val_scenes = 1
  c.input.workers = 1
  c.train.num_steps = 12
  c.train.pretrain_steps = 6
  c.train.warmup_steps = 2
  c.train.log_every = 2
  c.train.eval_every = 100
  c.train.checkpoint_every = 4
  c.train.keep_checkpoints = 2
  c.eval.batch_size = 2
  c.eval.num_samples = 2
  c.eval.ddim_steps = 2
  c.eval.max_batches = 1
  c.planner.test.iterations = 3
  return c
