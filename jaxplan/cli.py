"""Command-line helpers shared by train.py and evaluate.py."""
import sys


def flags_parser(argv):
  """absl's flag parsing with a bad flag or config override (a typo such as
  --config.train.lerning_rate, a value of the wrong type) reported as one line on stderr and exit
  code 2, instead of a traceback."""
  from absl import flags
  try:
    return flags.FLAGS(argv)
  except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as e:
    # ml_collections raises a KeyError whose str() is a repr, sometimes wrapped once more
    words = str(e).replace('\\n', ' ').replace("\\'", "'").split()
    if 'Did you mean' in ' '.join(words):
      words = (['unknown config key', repr(words[0].strip('\'"')) + ':'] + words[1:-1]
               + [words[-1].rstrip("'")])
    print('error: ' + ' '.join(words), file=sys.stderr)
    sys.exit(2)


def load_config(spec: str):
  """'configs/default.py' or 'configs/synthetic.py:smoke' -> the config (as train.py's
  --config reads it): for scripts that take a config path without absl's flags."""
  import importlib.util
  path, _, arg = spec.partition(':')
  mod_spec = importlib.util.spec_from_file_location('jaxplan_config', path)
  mod = importlib.util.module_from_spec(mod_spec)
  mod_spec.loader.exec_module(mod)
  return mod.get_config(arg) if arg else mod.get_config()
