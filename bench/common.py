"""Shared benchmark helpers: timing jitted calls, machine facts, markdown output, worktrees of
earlier commits for same-run comparisons."""
import csv
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

from jaxplan import xla_env

xla_env.apply()   # every bench script imports this module before it computes anything

import jax  # noqa: E402
import numpy as np  # noqa: E402


# two-sided 97.5 % Student-t quantiles by degrees of freedom (n - 1), for intervals over seeds
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571}


def across_seeds(values):
  """mean ± t-interval over per-seed means (n >= 2), else (mean, nan)."""
  v = np.asarray(values, float)
  if v.size < 2:
    return float(v.mean()), float('nan'), v.size
  return float(v.mean()), T975.get(v.size - 1, 1.96) * v.std(ddof=1) / np.sqrt(v.size), v.size


def fmt(m, h, scale=1.0):
  return f'{m * scale:.2f} ± {h * scale:.2f}' if np.isfinite(h) else f'{m * scale:.2f}'


def time_jitted(fn, *args, repeats=10, min_time=1.0):
  """Returns (compile_s, per_call_s_median, per_call_s_min) of a jitted fn on fixed args."""
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(*args))   # warm up
  times = []
  start = time.perf_counter()
  while len(times) < repeats or (time.perf_counter() - start < min_time and len(times) < 200):
    t = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t)
  return compile_s, float(np.median(times)), float(np.min(times))


def machine() -> str:
  cpu = platform.processor() or platform.machine()
  try:
    with open('/proc/cpuinfo') as f:
      for line in f:
        if line.startswith('model name'):
          cpu = line.split(':', 1)[1].strip()
          break
  except OSError:
    pass
  return (f'{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, '
          f'jax {jax.__version__} ({jax.default_backend()}), '
          f'XLA_FLAGS `{os.environ.get("XLA_FLAGS", "")}`')


def header(title: str) -> str:
  cmd = 'python ' + ' '.join(sys.argv)
  try:
    rev = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                         text=True, check=False).stdout.strip()
  except OSError:
    rev = '?'
  return (f'# {title}\n\n- command: `{cmd}`\n- machine: {machine()}\n'
          f'- date: {datetime.date.today().isoformat()}, commit {rev}\n\n')


CODE_PATHS = ('jaxplan', 'configs', 'bench', 'train.py', 'evaluate.py', 'main.py',
              ':(exclude)bench/results')   # git pathspecs; the results are outputs, not code


def _git(*args, root=None) -> str:
  root = root or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  try:
    return subprocess.run(['git', *args], capture_output=True, text=True, check=False,
                          cwd=root).stdout.strip()
  except OSError:
    return ''


def code_version(root=None) -> str:
  """The commit of the code behind a result: the last commit touching CODE_PATHS, with
  '+dirty-<hash of the uncommitted changes>' when they have any (then nothing made by another
  working tree matches it). 'unknown' outside a git checkout. root: the checkout (default:
  this one). Results written under bench/results are not code: writing them neither makes the
  tree dirty nor, once committed, changes the version."""
  commit = _git('log', '-1', '--format=%H', '--', *CODE_PATHS, root=root)
  if not commit:
    return 'unknown'
  changes = _git('status', '--porcelain', '--', *CODE_PATHS, root=root)
  if changes:
    diff = _git('diff', 'HEAD', '--', *CODE_PATHS, root=root) + changes
    return f'{commit[:12]}+dirty-{hashlib.sha1(diff.encode()).hexdigest()[:8]}'
  return commit[:12]


def checkpoint_step(wd) -> int:
  """The last step checkpointed in run folder `wd` (`jaxplan.train.checkpoint.latest_step` of its
  checkpoints/); 0 when there is none."""
  from jaxplan.train.checkpoint import latest_step
  return latest_step(os.path.join(wd, 'checkpoints'))


def logged_minutes(wd, upto: int) -> float:
  """Training minutes of steps 1..upto estimated from wd/metrics.csv: each logged steps_per_s
  covers the steps since the previous logged one (validation and data loading left out)."""
  if upto <= 0:
    return 0.0
  with open(os.path.join(wd, 'metrics.csv')) as f:
    rows = sorted((int(r['step']), float(r['value'])) for r in csv.DictReader(f)
                  if r['name'] == 'steps_per_s' and r['split'] == 'train'
                  and 0 < int(r['step']) <= upto)
  steps = [0] + [s for s, _ in rows]
  return sum((b - a) / rate for a, b, (_, rate) in zip(steps, steps[1:], rows)) / 60


def config_hash(config) -> str:
  """Short hash of an ml_collections config's full contents."""
  return hashlib.sha1(config.to_json(sort_keys=True).encode()).hexdigest()[:12]


def table(columns, rows) -> str:
  out = '| ' + ' | '.join(columns) + ' |\n|' + '|'.join('---' for _ in columns) + '|\n'
  for r in rows:
    out += '| ' + ' | '.join(str(x) for x in r) + ' |\n'
  return out


def write(path: str, text: str):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, 'w') as f:
    f.write(text)
  print(text)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class RevisionTrees:
  """Context manager: {rev: path} of temporary git worktrees of earlier commits, removed on
  exit (for benches that time this tree against them on the same machine, in one run)."""

  def __init__(self, revs, prefix='bench_'):
    self.revs, self.prefix, self.trees = list(revs), prefix, {}

  def __enter__(self):
    tmp = tempfile.mkdtemp(prefix=self.prefix)
    try:
      for rev in self.revs:
        path = os.path.join(tmp, rev)
        subprocess.run(['git', 'worktree', 'add', '--detach', '-q', path, rev], cwd=ROOT,
                       check=True)
        self.trees[rev] = path
    except BaseException:
      self.__exit__()
      raise
    return self.trees

  def __exit__(self, *exc):
    for path in self.trees.values():
      subprocess.run(['git', 'worktree', 'remove', '--force', path], cwd=ROOT, check=False)


def run_in_tree(tree, code, *args):
  """Runs python `code` (which prints one line 'RESULT <json>') in the checkout `tree`, in its
  own process, with this tree's XLA flags (jaxplan.xla_env: older trees' bench/common.py did not
  apply them) and returns the parsed JSON."""
  env = dict(os.environ, JAX_PLATFORMS='cpu', XLA_FLAGS=os.environ.get('XLA_FLAGS', ''))
  proc = subprocess.run([sys.executable, '-c', code, *args], cwd=tree, env=env,
                        capture_output=True, text=True, check=False)
  lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('RESULT ')]
  if proc.returncode or not lines:
    raise RuntimeError(f'{tree} {args}: timing failed:\n{proc.stderr[-2000:]}')
  return json.loads(lines[-1][len('RESULT '):])
