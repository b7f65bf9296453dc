"""Evaluates a trained run open loop (Table III) and closed loop (Table IV), with ablations:

  python evaluate.py --config configs/default.py --workdir runs/default
  python evaluate.py --config configs/default.py --workdir runs/default --ablation dipp,ctrv,m20
  python evaluate.py ... --noclosed_loop
  python evaluate.py ... --noopen_loop --closed_loop_source womd --input 'WOMD/validation/*'
  python evaluate.py ... --noopen_loop --closed_loop_source av2 --input 'AV2/val/*'
  python evaluate.py ... --noopen_loop --closed_loop_source risk \
      --config.eval.closed_loop.risk.family cut_in --config.eval.closed_loop.risk.p 0.3

Writes workdir/eval/: per-sample CSVs, open_loop.md, closed_loop.md, results.json and figures.
Known ablations: ours, dipp, il, il_prediction, ctrv, no_init, oracle, swap_weights, m5, m10,
m20. Separately trained runs, evaluated as ours: the vectorized map
(--config.predictor.encoder vector) and fixed cost weights (--config.train.learn_weights=False).
"""
import sys

from absl import app, flags, logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file('config', None, 'config file (configs/*.py)', lock_config=True)
flags.DEFINE_string('workdir', None, 'the training run to evaluate')
flags.DEFINE_string('ablation', '', 'comma-separated ablations (default: config.eval.ablations)')
flags.DEFINE_bool('closed_loop', True, 'also run the closed-loop simulation')
flags.DEFINE_string('out', None, 'output folder (default: workdir/eval)')
flags.DEFINE_enum('checkpoint', 'latest', ['latest', 'best'], 'which checkpoint to evaluate')
flags.DEFINE_bool('open_loop', True, 'run the open-loop evaluation on the val split')
flags.DEFINE_enum('closed_loop_source', None, ['synthetic', 'risk', 'womd', 'av2'],
                  'closed-loop scenes (default: config.eval.closed_loop.source)')
flags.DEFINE_string('input', None, 'womd: a glob of Scenario TFRecord files; av2: a glob of '
                    'scenario directories (config.eval.closed_loop.input)')
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from jaxplan.eval.run import evaluate
  from jaxplan.train.checkpoint import CheckpointError
  from jaxplan.train.config_check import ConfigError, check_config
  try:
    config = FLAGS.config
    if FLAGS.closed_loop_source is not None:
      config.eval.closed_loop.source = FLAGS.closed_loop_source
    if FLAGS.input is not None:
      config.eval.closed_loop.input = FLAGS.input
    check_config(config)
    abl = [a for a in FLAGS.ablation.split(',') if a] or None
    evaluate(config, FLAGS.workdir, abl, FLAGS.closed_loop, FLAGS.out,
             checkpoint=FLAGS.checkpoint, open_loop=FLAGS.open_loop)
  except (ConfigError, FileNotFoundError, ValueError, CheckpointError) as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)


if __name__ == '__main__':
  from jaxplan.cli import flags_parser
  app.run(main, flags_parser=flags_parser)
