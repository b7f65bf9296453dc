"""A tiny training config for tests: python train.py --config tests/train/tiny_config.py ...
(configs/synthetic.py's smoke size, with enough steps and checkpoints to test resume). Only
logging, checkpoints and evaluation sizes change, never a shape or the schedule (both are in
the compiled programs): the tiny runs, the results-pipeline smoke test and the
in-process tests then compile the same programs, reused from the suite's compilation cache."""
from configs import synthetic


def get_config():
  c = synthetic.get_config('smoke')
  c.train.log_every = 2
  c.train.checkpoint_every = 4
  c.train.keep_checkpoints = 2
  c.eval.max_batches = 1
  c.eval.true_draws = 2
  c.eval.true_draw_scenes = 2
  return c
