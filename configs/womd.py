"""The paper's WOMD settings (GPU scale). Convert the data first (see README, "Real data"):

  python -m jaxplan.data.convert --source womd --input 'WOMD/training_20s/*' --out data/womd/train
  python -m jaxplan.data.convert --source womd --input 'WOMD/validation/*' --out data/womd/val
  python train.py --config configs/womd.py --workdir runs/womd \
      --config.input.train_dir data/womd/train --config.input.val_dir data/womd/val
"""
from configs import default


def paper_predictor(c):
  """Paper-size predictor: 256 wide, one token per future step, full-rate memory."""
  p = c.predictor
  p.dim = 256
  p.heads = 8
  p.gat_layers = 3
  p.denoiser_layers = 4
  p.ff_mult = 4
  p.memory_stride = 1
  p.steps_per_token = 1


def paper_training(c):
  """Batch 512, 100 epochs of which 80 pre-train, Adam, 2000 warm-up steps, lr 5e-4, clip 5,
  loss weights 1/1/1 (no DDPM term in the joint stage), 2 GN iterations at 0.4 in training."""
  c.batch_size = 512
  t = c.train
  t.num_steps = -1
  t.num_epochs = 100.0
  t.pretrain_epochs = 80.0
  t.learning_rate = 5e-4
  t.warmup_steps = 2000
  t.end_lr_factor = 0.0
  t.clip_norm = 5.0
  t.loss_weights.prediction = 1.0
  t.loss_weights.cost = 1.0
  t.loss_weights.planning = 1.0
  t.loss_weights.denoise = 0.0
  t.include_ev = False          # the paper scores the surrounding agents only
  t.planner_grad_to_agents = True
  t.log_every = 100
  t.eval_every = 5000
  t.checkpoint_every = 2000
  t.keep_checkpoints = 3
  c.planner.train.iterations = 2
  c.planner.train.step_size = 0.4
  c.eval.batch_size = 64
  c.eval.max_batches = 50


def get_config():
  c = default.get_config()
  paper_predictor(c)
  paper_training(c)
  c.input.source = 'shards'
  c.input.train_dir = 'data/womd/train'
  c.input.val_dir = 'data/womd/val'
  return c
