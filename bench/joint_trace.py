"""Diagnostic: configs/synthetic.py (seed 0) validated every 250 steps through its joint stage.

  python bench/joint_trace.py [WORKDIR]    (default runs/joint_trace_s0)

Pre-trains to the end of pre-training (validating there), then resumes with validation every
250 steps: how minADE and the spread move inside the joint stage (metrics.csv in WORKDIR).
Results: bench/results/predictor_quality.md.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench.predictor_quality import lever_config  # noqa: E402
from jaxplan.train.loop import train_and_evaluate  # noqa: E402


def main(wd: str):
  c = lever_config('full', 'joint', 0)
  pre = c.train.pretrain_steps
  c.train.eval_every = pre
  c.train.checkpoint_every = pre
  train_and_evaluate(c, wd, stop_after=pre)
  c.train.eval_every = 250
  train_and_evaluate(c, wd)


if __name__ == '__main__':
  main(sys.argv[1] if len(sys.argv) > 1 else 'runs/joint_trace_s0')
