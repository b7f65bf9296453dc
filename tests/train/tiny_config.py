"""A tiny training config for tests: python train.py --config tests/train/tiny_config.py ...
(configs/synthetic.py's smoke size, with enough steps and checkpoints to test resume)."""
from configs import synthetic


def get_config():
  c = synthetic.get_config('smoke')
  c.predictor.num_samples = 2
  c.train.num_steps = 12
  c.train.pretrain_steps = 6
  c.train.warmup_steps = 2
  c.train.log_every = 2
  c.train.checkpoint_every = 4
  c.train.keep_checkpoints = 2
  c.eval.batch_size = 2
  c.eval.num_samples = 2
  c.eval.max_batches = 1
  c.eval.true_draws = 2
  c.eval.true_draw_scenes = 2
  return c
