"""The bigger CPU run behind bench/results/synthetic.md (about an hour on 2 cores):

  python train.py --config configs/synthetic.py --workdir runs/synthetic
"""
from configs import default


def get_config():
  c = default.get_config()
  c.batch_size = 32
  c.input.train_scenes = 800
  c.input.val_scenes = 60
  c.train.num_steps = 6000
  c.train.pretrain_steps = 4000
  c.train.learning_rate = 1e-3
  c.train.warmup_steps = 200
  c.train.log_every = 50
  c.train.eval_every = 1000
  c.train.checkpoint_every = 500
  c.eval.batch_size = 30
  return c
