"""Reliability: every bad input of issue #18 tried as a user would, and what the user sees.

  python bench/reliability.py            # all cases -> bench/results/reliability.md (~5 min)
  python bench/reliability.py --quick    # the cases that train nothing (the suite runs these)

Each case builds its bad input in a fresh folder, runs the command a user would run (a CLI in a
subprocess, or the library call a REPL user would make), and records the exit code (or the
exception), the first line of the message (a traceback is reported as one, with its length), and
whether the files the command must not touch changed. Each case states what it should show; the
table marks the cases that do not.
"""
import argparse
import dataclasses
import glob
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import Callable, Optional

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
REAL = os.path.join(ROOT, '..', 'shared', 'data', 'real')
TINY = 'tests/train/tiny_config.py'    # configs/synthetic.py's smoke size with 12 steps


@dataclasses.dataclass
class Spec:
  """What a case runs: argv (a subprocess in the repository root) or call (in this process);
  watch: a folder that must not change (None: not checked); want: the code (int, 'error' for
  any exception / non-zero exit); want_in: substrings the message must hold; want_changed."""
  argv: Optional[list] = None
  call: Optional[Callable] = None
  watch: Optional[str] = None
  want: object = 'error'
  want_in: tuple = ()
  want_changed: Optional[bool] = False
  env: Optional[dict] = None
  then: Optional[Callable] = None     # called after the run: returns a note (str) or raises


@dataclasses.dataclass
class Result:
  item: str
  name: str
  code: str
  message: str
  changed: Optional[bool]
  ok: bool
  seconds: float


CASES = []


def case(item, name, quick=True, needs_real=False):
  def register(fn):
    CASES.append((item, name, quick, needs_real, fn))
    return fn
  return register


def snapshot(path):
  """{relative path: content hash} of every file under `path` ({} if absent)."""
  out = {}
  for r, _, files in os.walk(path):
    for f in files:
      p = os.path.join(r, f)
      with open(p, 'rb') as fh:
        out[os.path.relpath(p, path)] = hashlib.sha1(fh.read()).hexdigest()
  return out


def first_line(stderr: str, stdout: str) -> str:
  """What the user reads: a traceback as one line with its length, else the 'error:' line, else
  the first 'warning:' line, else the first line printed (progress bars left out)."""
  lines = [ln.strip() for ln in stderr.replace('\r', '\n').splitlines()
           if ln.strip() and '%|' not in ln and 'it/s]' not in ln]
  if any(ln.startswith('Traceback') for ln in lines):
    return f'traceback ({len(lines)} lines): {lines[-1]}'
  for prefixes in (('error', 'fatal'), ('warning',)):      # the error, else the first warning
    for ln in lines:
      if ln.lower().startswith(prefixes) or (prefixes[0] == 'error' and ': error: ' in ln):
        return ln
  out = [ln.strip() for ln in stdout.splitlines() if ln.strip()]
  return (lines or out or [''])[0]


def _env(extra=None):
  env = dict(os.environ, PYTHONPATH=ROOT, **(extra or {}))
  env.pop('XLA_FLAGS', None)
  return env


def run_case(item, name, fn, tmp) -> Result:
  spec = fn(tmp)
  before = snapshot(spec.watch) if spec.watch else None
  t0 = time.perf_counter()
  if spec.argv is not None:
    r = subprocess.run(spec.argv, cwd=ROOT, env=_env(spec.env), capture_output=True, text=True,
                       timeout=900)
    code, msg = r.returncode, first_line(r.stderr, r.stdout)
    failed = r.returncode != 0
  else:
    try:
      value = spec.call()
      code, msg, failed = 'returns', str(value), False
    except Exception as e:         # noqa: BLE001  (any exception is an outcome to report)
      text = str(e).strip().splitlines()
      code, msg, failed = f'raises {type(e).__name__}', text[0] if text else '', True
  seconds = time.perf_counter() - t0
  changed = None if spec.watch is None else snapshot(spec.watch) != before
  note = ''
  ok = (failed if spec.want == 'error' else code == spec.want)
  ok = ok and all(s in msg for s in spec.want_in) and 'traceback' not in msg
  if spec.want_changed is not None and spec.watch is not None:
    ok = ok and changed == spec.want_changed
  if spec.then is not None:
    try:
      note = spec.then()
    except AssertionError as e:
      ok, note = False, f'check failed: {e}'
  if note:
    msg = f'{msg} [{note}]'
  return Result(item, name, str(code), msg.replace(tmp, '<tmp>'), changed, ok, seconds)


# --- shared inputs ---------------------------------------------------------------------------

def tiny_config():
  from tests.train import tiny_config as t
  return t.get_config()


def _shard_dir(tmp, name='shards'):
  """A folder with one small synthetic shard in the tiny config's shapes."""
  from jaxplan.data import convert
  from jaxplan.data.features import FeatureConfig
  d = os.path.join(tmp, name)
  convert.run('synthetic', [[0]], d, fcfg=FeatureConfig.from_config(tiny_config().data),
              progress=False)
  return d, glob.glob(os.path.join(d, '*.npz'))[0]


def _open_source(d):
  from jaxplan.data import pipeline
  from jaxplan.data.features import FeatureConfig
  from jaxplan.data.shards import expected_shapes
  src = pipeline.ShardSource(d, shapes=expected_shapes(FeatureConfig.from_config(
      tiny_config().data)))
  return f'{len(src)} samples from {len(src.paths)} shard(s)'


def _train(workdir, cache, *extra):
  return [sys.executable, 'train.py', '--config', TINY, '--workdir', workdir,
          f'--config.input.cache_dir={cache}', *extra]


_FINISHED = {}


def finished_run(tmp):
  """A copy of a finished tiny run (trained once per bench run) and its cache folder."""
  if 'dir' not in _FINISHED:
    base = tempfile.mkdtemp(prefix='reliability-run-')
    cache, wd = os.path.join(base, 'cache'), os.path.join(base, 'run')
    r = subprocess.run(_train(wd, cache), cwd=ROOT, env=_env(), capture_output=True, text=True)
    if r.returncode:
      raise RuntimeError('the tiny training run failed:\n' + r.stderr[-2000:])
    _FINISHED.update(dir=wd, cache=cache)
  wd = os.path.join(tmp, 'run')
  shutil.copytree(_FINISHED['dir'], wd)
  return wd, _FINISHED['cache']


def _spoil_checkpoint(wd, step, how):
  d = os.path.join(wd, 'checkpoints', str(step))
  for r, _, files in os.walk(d):
    for f in files:
      p = os.path.join(r, f)
      if how == 'metadata' and f == '_METADATA':
        os.remove(p)
      elif how == 'truncate' and os.path.basename(r) == 'd':
        with open(p, 'r+b') as fh:
          fh.truncate(os.path.getsize(p) // 3)


def _metrics_steps_unique(wd):
  import csv
  with open(os.path.join(wd, 'metrics.csv')) as f:
    rows = [tuple(r[:3]) for r in list(csv.reader(f))[1:]]        # (step, split, metric)
  assert len(rows) == len(set(rows)), f'{len(rows) - len(set(rows))} repeated metrics.csv rows'
  return 'metrics.csv: no repeated (step, split, metric) rows'


# --- 1, 2, 3: training data, re-runs, checkpoints (these train: not in --quick) --------------

@case('1', 'NaN in one shard\'s agents, train.py on that folder', quick=False)
def _nan_shard(tmp):
  d, shard = _shard_dir(tmp)
  arrays = dict(np.load(shard))
  arrays['agents'][0, 0, -1, 0] = np.nan            # the EV's position now: valid
  np.savez_compressed(shard, **arrays)
  wd = os.path.join(tmp, 'run')
  return Spec(argv=_train(wd, os.path.join(tmp, 'cache'), '--config.input.source=shards',
                          f'--config.input.train_dir={d}', f'--config.input.val_dir={d}'),
              watch=tmp, want=2, want_in=(os.path.basename(shard), 'non-finite'))


@case('2', 're-run of a finished run', quick=False)
def _rerun(tmp):
  wd, cache = finished_run(tmp)
  return Spec(argv=_train(wd, cache), watch=wd, want=0, want_in=('finished at step 12',))


@case('2', 're-run with another width in the same workdir', quick=False)
def _rerun_width(tmp):
  wd, cache = finished_run(tmp)
  width = tiny_config().predictor.dim
  return Spec(argv=_train(wd, cache, f'--config.predictor.dim={2 * width}'), watch=wd,
              want=2, want_in=('config.predictor.dim',))


@case('2', 'raise num_steps to continue a finished run', quick=False)
def _continue(tmp):
  wd, cache = finished_run(tmp)
  return Spec(argv=_train(wd, cache, '--config.train.num_steps=16'), watch=wd, want=0,
              want_changed=True, then=lambda: _metrics_steps_unique(wd))


@case('3', 'latest checkpoint with a truncated data file, resume', quick=False)
def _ckpt_truncated(tmp):
  wd, cache = finished_run(tmp)
  _spoil_checkpoint(wd, 12, 'truncate')
  return Spec(argv=_train(wd, cache, '--config.train.num_steps=16'), want=0,
              want_in=('checkpoint step 12 is damaged',), want_changed=None,
              then=lambda: _metrics_steps_unique(wd))


@case('3', 'latest checkpoint without _METADATA, evaluate.py', quick=False)
def _ckpt_metadata_eval(tmp):
  wd, cache = finished_run(tmp)
  _spoil_checkpoint(wd, 12, 'metadata')
  return Spec(argv=[sys.executable, 'evaluate.py', '--config', TINY, '--workdir', wd,
                    f'--config.input.cache_dir={cache}', '--ablation', 'ours',
                    '--noclosed_loop', '--out', os.path.join(tmp, 'eval')],
              want=0, want_in=('checkpoint step 12 is damaged',), want_changed=None)


@case('3', 'every checkpoint damaged, resume', quick=False)
def _ckpt_all(tmp):
  wd, cache = finished_run(tmp)
  for s in os.listdir(os.path.join(wd, 'checkpoints')):
    if s.isdigit():
      _spoil_checkpoint(wd, int(s), 'truncate')
  return Spec(argv=_train(wd, cache, '--config.train.num_steps=16'), want=2,
              want_in=('no intact checkpoint',), want_changed=None)


# --- 4: the planner (library calls) --------------------------------------------------------

_PLAN = {}


def _plan_problem():
  from jaxplan.planner import examples
  p = examples.crossing_problem(num_samples=4, num_crossing=1)
  return {k: np.asarray(v)[None].copy() for k, v in p.items()}


def _plan_outcome(p):
  """check_plan_inputs' error (the case's message) and plan()'s ok / converged flags."""
  import jax
  from jaxplan.planner import PlannerConfig, check_plan_inputs, plan
  if 'fn' not in _PLAN:
    cfg = PlannerConfig()
    w = {k: 1.0 for k in cfg.terms}
    _PLAN['fn'] = jax.jit(lambda q: plan(q['ev_state'], q['u0'], q['agents'], q['agents_size'],
                                         q['agents_valid'], q['route'], q['speed_limit'], w,
                                         cfg=cfg, ev_size=q['ev_size'], iterations=5,
                                         step_size=0.3))
  res = _PLAN['fn'](p)
  flags = f'plan(): ok={bool(res.ok[0])}, converged={bool(res.converged[0])}'
  try:
    check_plan_inputs(p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'],
                      p['route'], p['speed_limit'], p['ev_size'])
  except ValueError as e:
    raise ValueError(f'{e}; {flags}') from None
  return flags


def _planner_case(name, spoil, want_in):
  @case('4', name)
  def fn(tmp):
    p = _plan_problem()
    spoil(p)
    return Spec(call=lambda: _plan_outcome(p), want_in=want_in + ('ok=False',))
  return fn


_planner_case('valid agent with a NaN size', lambda p: p['agents_size'].__setitem__(
    (0, 0, 0), np.nan), ('size of a valid agent',))
_planner_case('valid agent with a NaN future (one sample)', lambda p: p['agents'].__setitem__(
    (0, 1, 0, 7, 1), np.nan), ('future of a valid agent',))
_planner_case('route with one distinct point', lambda p: p.__setitem__(
    'route', np.repeat(p['route'][:, :1], p['route'].shape[1], 1)), ('two distinct points',))
_planner_case('NaN EV speed', lambda p: p['ev_state'].__setitem__((0, 3), np.nan), ('ev_state',))
_planner_case('NaN speed limit', lambda p: p.__setitem__('speed_limit', p['speed_limit'] * np.nan),
              ('speed_limit',))


@case('4', 'route of one point')
def _route_one(tmp):
  from jaxplan.planner import check_plan_inputs
  p = _plan_problem()
  p['route'] = p['route'][:, :1]
  return Spec(call=lambda: check_plan_inputs(
      p['ev_state'], p['u0'], p['agents'], p['agents_size'], p['agents_valid'], p['route'],
      p['speed_limit'], p['ev_size']), want_in=('R >= 2',))


@case('4', 'NaN where an agent is invalid (padding): planned normally')
def _nan_padding(tmp):
  p = _plan_problem()
  p['agents'][:, :, 2] = np.nan                     # agents 1.. are invalid padding
  return Spec(call=lambda: _plan_outcome(p), want='returns', want_in=('ok=True',))


# --- 5: shards (opening a source, as training does) -----------------------------------------

def _shard_case(name, spoil, want_in, want='error'):
  @case('5', name)
  def fn(tmp):
    d, shard = _shard_dir(tmp)
    spoil(d, shard)
    return Spec(call=lambda: _open_source(d), watch=d if want == 'error' else None, want=want,
                want_in=want_in)
  return fn


def _truncate(d, p):
  data = open(p, 'rb').read()
  open(p, 'wb').write(data[:len(data) // 2])


def _flip(d, p):
  data = bytearray(open(p, 'rb').read())
  data[len(data) // 3] ^= 0xFF
  open(p, 'wb').write(bytes(data))


def _reshape(d, p):
  arrays = dict(np.load(p))
  np.savez(p, **{**arrays, 'agents': arrays['agents'][:, :, :5]})


def _partial(d, p):
  shutil.copy(p, p.replace('.npz', '_b.npz.partial'))     # what an interrupted write leaves


_shard_case('truncated .npz', _truncate, ('unreadable shard', '.npz'))
_shard_case('a byte flipped inside a member', _flip, ('.npz',))
_shard_case('shard of another history length', _reshape, ("field 'agents' has per-sample shape",))
_shard_case('leftover partial write beside a good shard', _partial, ('from 1 shard',),
            want='returns')


# --- 6: the converter ----------------------------------------------------------------------

def _convert(*args):
  return [sys.executable, '-m', 'jaxplan.data.convert', *args]


@case('6', 'zero-byte WOMD input')
def _zero_byte(tmp):
  f = os.path.join(tmp, 'empty.tfrecord')
  open(f, 'wb').close()
  out = os.path.join(tmp, 'out')
  return Spec(argv=_convert('--source', 'womd', '--input', f, '--out', out), want=0,
              want_changed=None, then=lambda: _skipped(out, 'empty file (0 bytes)'))


def _skipped(out, text):
  s = json.load(open(os.path.join(out, 'summary.json')))
  assert any(text in x for x in s['skipped']), s['skipped']
  return f'summary.json skipped: {s["skipped"][0]}'


@case('6', 'output folder that cannot be created')
def _unwritable(tmp):
  blocker = os.path.join(tmp, 'a_file')
  open(blocker, 'w').write('x')
  return Spec(argv=_convert('--source', 'synthetic', '--num', '2', '--out',
                            os.path.join(blocker, 'out')), watch=tmp, want=2,
              want_in=('cannot write to the output folder',))


@case('6', 'resume, then more seeds into the same folder: summary.json accumulates')
def _accumulate(tmp):
  from jaxplan.data import convert
  out = os.path.join(tmp, 'out')
  convert.main(['--source', 'synthetic', '--num', '2', '--out', out])

  def again():
    convert.main(['--source', 'synthetic', '--num', '2', '--out', out])
    total = convert.main(['--source', 'synthetic', '--num', '1', '--seed', '7', '--out', out])
    on_disk = json.load(open(os.path.join(out, 'summary.json')))
    assert on_disk['scenes'] == 3, on_disk
    return f"summary.json: {on_disk['inputs']} inputs, {on_disk['scenes']} scenes " \
           f"(this run {total['run']['scenes']})"
  return Spec(call=again, want='returns', want_in=('3 scenes',))


@case('6', 'SIGTERM to the converter with 2 workers', quick=False)
def _sigterm(tmp):
  out = os.path.join(tmp, 'out')

  def go():
    proc = subprocess.Popen(_convert('--source', 'synthetic', '--num', '2000', '--workers', '2',
                                     '--out', out), cwd=ROOT, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(12)                                   # the workers are converting by now
    kids = child_pids(proc.pid)
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60)
    time.sleep(3)
    alive = [k for k in kids if is_alive(k)]
    for k in alive:
      os.kill(k, signal.SIGKILL)
    before = snapshot(out)
    time.sleep(3)
    assert snapshot(out) == before, 'files still being written'
    assert not alive, f'{len(alive)} of {len(kids)} children outlived the parent'
    return f'exit {rc}; {len(kids)} children, none left running; nothing written afterwards'
  return Spec(call=go, want='returns', want_in=('none left',))


def child_pids(pid):
  """Live or zombie children of `pid` (Linux /proc)."""
  kids = []
  for d in os.listdir('/proc'):
    try:
      if d.isdigit() and int(open(f'/proc/{d}/stat').read().rsplit(')', 1)[1].split()[1]) == pid:
        kids.append(int(d))
    except (OSError, ValueError, IndexError):
      pass
  return kids


def is_alive(pid):
  """Whether `pid` runs (not gone, not a zombie)."""
  try:
    return open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[0] != 'Z'
  except OSError:
    return False


# --- 7: AV2 (the shared real sample, spoilt one way per case) -------------------------------

def _av2_case(name, spoil, names, want_in=()):
  """names: 'parquet' or 'map', the file the message must name."""
  @case('7', name, needs_real=True)
  def fn(tmp):
    from jaxplan.data.av2 import load_av2
    src = sorted(d for d in glob.glob(os.path.join(REAL, 'av2', '*')) if os.path.isdir(d))[0]
    d = os.path.join(tmp, 'scenario')
    shutil.copytree(src, d)
    files = {'parquet': glob.glob(os.path.join(d, '*.parquet'))[0],
             'map': glob.glob(os.path.join(d, '*.json'))[0]}
    spoil(files['parquet'], files['map'])
    return Spec(call=lambda: load_av2(d), watch=d,
                want_in=(os.path.basename(files[names]),) + want_in)
  return fn


def _rows(parquet, n=None, dup=0):
  import pyarrow as pa
  import pyarrow.parquet as pq
  t = pq.read_table(parquet)
  pq.write_table(pa.concat_tables([t, t.slice(0, dup)]) if dup else t.slice(0, n), parquet)


def _map(mapf, edit):
  text = open(mapf).read()
  open(mapf, 'w').write(edit(text))


def _no_centerline(text):
  m = json.loads(text)
  lane = next(iter(m['lane_segments'].values()))
  del lane['centerline']
  return json.dumps(m)


_av2_case('0-row scenario parquet', lambda p, m: _rows(p, n=0), 'parquet', ('no rows',))
_av2_case('duplicate (track, timestep) rows', lambda p, m: _rows(p, dup=5), 'parquet',
          ('duplicate',))
_av2_case('truncated map JSON', lambda p, m: _map(m, lambda t: t[:len(t) // 2]), 'map')
_av2_case('empty map JSON', lambda p, m: _map(m, lambda t: ''), 'map')
_av2_case('lane without centerline', lambda p, m: _map(m, _no_centerline), 'map',
          ('centerline',))


# --- 8: smaller ones -------------------------------------------------------------------------

@case('8', 'config key typo (--config.train.lerning_rate)', quick=False)
def _typo(tmp):
  wd = os.path.join(tmp, 'run')
  return Spec(argv=_train(wd, os.path.join(tmp, 'cache'), '--config.train.lerning_rate=1'),
              watch=tmp, want_in=('lerning_rate', 'learning_rate'))


@case('8', 'synthetic CLI --seed -5')
def _neg_seed(tmp):
  return Spec(argv=[sys.executable, '-m', 'jaxplan.data.synthetic', '--num', '1', '--seed', '-5',
                    '--out', os.path.join(tmp, 'o')], watch=tmp, want_in=('seed',))


@case('8', 'synthetic CLI --duration 0')
def _zero_duration(tmp):
  return Spec(argv=[sys.executable, '-m', 'jaxplan.data.synthetic', '--num', '1', '--duration',
                    '0', '--out', os.path.join(tmp, 'o')], watch=tmp, want_in=('duration',))


@case('8', 'generate_scene with an unknown layout')
def _layout(tmp):
  from jaxplan.data.synthetic import generate_scene
  return Spec(call=lambda: generate_scene(0, layout='roundabout'), want_in=('known:', 'tjunction'))


@case('8', "the README's commands use flags that exist")
def _readme(tmp):
  def check():
    text = open(os.path.join(ROOT, 'README.md')).read()
    assert '--no_closed_loop' not in text, 'README uses --no_closed_loop'
    return 'README: --noclosed_loop only'
  return Spec(call=check, want='returns')


def run_all(quick=False, progress=True):
  """Runs the cases (all, or those that train nothing); returns [Result]."""
  results = []
  for item, name, is_quick, needs_real, fn in CASES:
    if quick and not is_quick:
      continue
    if needs_real and not os.path.isdir(REAL):
      results.append(Result(item, name, 'skipped', f'{REAL} absent', None, True, 0.0))
      continue
    tmp = tempfile.mkdtemp(prefix='reliability-')
    try:
      results.append(run_case(item, name, fn, tmp))
    finally:
      shutil.rmtree(tmp, ignore_errors=True)
    if progress:
      r = results[-1]
      print(f"{'ok ' if r.ok else 'BAD'} {r.item} {r.name}: {r.code}: {r.message[:150]}",
            flush=True)
  return results


def main():
  from bench.common import header, table, write
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--quick', action='store_true', help='only the cases that train nothing')
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'reliability.md'))
  args = ap.parse_args()
  results = run_all(args.quick)
  for d in (_FINISHED.get('dir'),):
    if d:
      shutil.rmtree(os.path.dirname(d), ignore_errors=True)
  text = header('Reliability: bad inputs and what the user sees')
  text += ('Items as numbered in issue #18. *code*: exit code of the command (or what the '
           'library call does); *message*: the first line the user reads; *disk changed*: '
           'whether the files the command must leave alone changed (– where the command is '
           'meant to write, e.g. a resume). *as intended*: the case showed what it should.\n\n')
  rows = [(r.item, r.name, f'`{r.code}`', r.message.replace('|', '\\|')[:300],
           {None: '–', True: 'yes', False: 'no'}[r.changed], 'yes' if r.ok else '**NO**',
           f'{r.seconds:.1f}') for r in results]
  text += table(['#', 'case', 'code', 'message', 'disk changed', 'as intended', 's'], rows)
  bad = [r for r in results if not r.ok]
  text += (f'\n{len(results) - len(bad)} of {len(results)} cases as intended.\n'
           'Not run here: a real multi-process `jax.distributed` launch whose coordinator is '
           'unreachable (it waits for the coordinator\'s timeout, minutes); the unit test '
           '`test_distributed_is_initialised_for_several_processes_only` covers the decision.\n')
  write(args.out, text)
  print(f'{len(results) - len(bad)} of {len(results)} as intended -> {args.out}')
  return 1 if bad else 0


if __name__ == '__main__':
  sys.exit(main())
