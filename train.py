"""Trains the planning model: python train.py --config configs/default.py --workdir runs/default

Any config field can be overridden on the command line (--config.batch_size 8,
--config.train.num_steps 200, --config.input.source shards --config.input.train_dir DIR ...).
A workdir that already holds a checkpoint resumes from it. Several processes (multi-host):
set JAX's coordinator environment (or run under SLURM / Open MPI); jax.distributed is
initialised before anything else runs.
"""
import sys

from absl import app, flags, logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file('config', None, 'config file (configs/*.py)', lock_config=True)
flags.DEFINE_string('workdir', None, 'output folder: checkpoints, metrics.csv, TensorBoard, PNGs')
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)   # orbax logs every save at INFO
  from jaxplan.train.sharding import initialize_distributed
  try:
    initialize_distributed()      # several processes only; a single one has nothing to set up
  except RuntimeError as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)
  from jaxplan.data.shards import ShardError
  from jaxplan.train.checkpoint import CheckpointError
  from jaxplan.train.config_check import ConfigError
  from jaxplan.train.loop import train_and_evaluate
  try:
    final, _ = train_and_evaluate(FLAGS.config, FLAGS.workdir)
  except (ConfigError, FileNotFoundError, ShardError, FloatingPointError, CheckpointError) as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)
  print('final validation: ' + ', '.join(f'{k} {v:.4g}' for k, v in final.items()))


if __name__ == '__main__':
  from jaxplan.cli import flags_parser
  app.run(main, flags_parser=flags_parser)
