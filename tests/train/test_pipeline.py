import numpy as np
import pytest

from jaxplan.batch import FIELDS
from jaxplan.data import pipeline
from jaxplan.data.shards import read_shard, write_shard
from jaxplan.train.checkpoint import Checkpoints


def _fake_samples(n, offset=0):
  """Minimal dict samples (the pipeline only stacks FIELDS): speed_limit carries the index."""
  return [{f: np.full((2,), offset + i, np.float32) for f in FIELDS} for i in range(n)]


class _Src:
  def __init__(self, n):
    self.items = _fake_samples(n)

  def __len__(self):
    return len(self.items)

  def __getitem__(self, i):
    return self.items[i]


def _cfg(tiny, batch_size=4, seed=0):
  c = tiny['cfg'].copy_and_resolve_references()
  c.batch_size = batch_size
  c.input.shuffle_seed = seed
  return c


def _ids(batch):
  return batch['speed_limit'][:, 0].astype(int).tolist()


def test_shard_source_indexes_across_shards(tiny, tmp_path):
  src = tiny['train_src']
  assert len(src) >= 3
  full = read_shard(src.paths[0])
  for i in (0, len(full.speed_limit) - 1):
    for f in FIELDS:
      np.testing.assert_array_equal(src[i][f], getattr(full, f)[i])
  # two shards of the same samples: indices continue across the boundary
  rows = [{f: getattr(full, f)[i] for f in FIELDS} for i in range(len(full.speed_limit))]
  import types
  as_sample = lambda r: types.SimpleNamespace(**r)
  write_shard(tmp_path / 'a.npz', [as_sample(r) for r in rows[:2]])
  write_shard(tmp_path / 'b.npz', [as_sample(r) for r in rows[2:3]])
  two = pipeline.ShardSource(str(tmp_path))
  assert len(two) == 3
  np.testing.assert_array_equal(two[2]['agents'], rows[2]['agents'])
  with pytest.raises(IndexError, match='out of range'):
    two[3]


def test_shard_reads_from_several_threads_never_parse_headers_at_once(tiny, monkeypatch):
  """np.load parses headers with ast.literal_eval, which CPython 3.11 cannot run in two threads
  at once (a SystemError seen mid-training from grain's prefetch threads): shard reads take
  turns. A slowed-down literal_eval records how many threads are inside it at a time."""
  import ast
  import threading
  import time
  from jaxplan.data.shards import load_arrays
  inside, most, lock = [0], [0], threading.Lock()
  parse = ast.literal_eval

  def slow_parse(text):
    with lock:
      inside[0] += 1
      most[0] = max(most[0], inside[0])
    time.sleep(0.002)
    try:
      return parse(text)
    finally:
      with lock:
        inside[0] -= 1
  monkeypatch.setattr(ast, 'literal_eval', slow_parse)
  path = tiny['train_src'].paths[0]
  want = load_arrays(path)
  errors = []

  def read():
    try:
      for _ in range(3):
        got = load_arrays(path)
        assert all(np.array_equal(got[f], want[f]) for f in FIELDS)
    except Exception as e:  # noqa: BLE001 (reported below)
      errors.append(e)
  threads = [threading.Thread(target=read) for _ in range(4)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert not errors, errors
  assert most[0] == 1


def test_missing_or_empty_data_dir_is_a_clear_error(tmp_path):
  with pytest.raises(FileNotFoundError, match='does not exist'):
    pipeline.ShardSource(str(tmp_path / 'nope'))
  with pytest.raises(FileNotFoundError, match='no .npz sample shards'):
    pipeline.ShardSource(str(tmp_path))
  np.savez(tmp_path / 'bad.npz', x=np.zeros(3))
  with pytest.raises(ValueError, match='bad.npz: not a sample shard'):
    pipeline.ShardSource(str(tmp_path))


def test_train_iterator_shuffles_by_seed_covers_epochs_and_resumes(tiny):
  src = _Src(10)
  it = pipeline.train_iterator(src, _cfg(tiny, 5, seed=0))
  epoch1 = _ids(next(it)) + _ids(next(it))
  epoch2 = _ids(next(it)) + _ids(next(it))
  assert sorted(epoch1) == list(range(10)) and sorted(epoch2) == list(range(10))
  assert epoch1 != epoch2                                    # reshuffled every epoch
  again = pipeline.train_iterator(src, _cfg(tiny, 5, seed=0))
  assert _ids(next(again)) == epoch1[:5]                     # deterministic by seed
  other = pipeline.train_iterator(src, _cfg(tiny, 5, seed=1))
  assert _ids(next(other)) + _ids(next(other)) != epoch1
  # state after 3 batches -> a fresh iterator continues identically
  it = pipeline.train_iterator(src, _cfg(tiny, 5))
  for _ in range(3):
    next(it)
  state = it.get_state()
  expect = [_ids(next(it)) for _ in range(3)]
  resumed = pipeline.train_iterator(src, _cfg(tiny, 5))
  resumed.set_state(state)
  assert [_ids(next(resumed)) for _ in range(3)] == expect



def test_train_iterator_reads_only_a_few_batches_ahead(tiny):
  """grain's default read options (16 threads, a 500-batch buffer) read hundreds of batches a
  short run never uses, on the cores its compiles need: the iterator reads at most
  input.prefetch_batches ahead, with input.read_threads threads; 0 threads reads on demand."""
  import time

  class Counting(_Src):
    def __getitem__(self, i):
      self.reads += 1
      return super().__getitem__(i)

  for threads, ahead in ((1, 3), (0, 0)):
    src = Counting(1000)
    src.reads = 0
    cfg = _cfg(tiny, 2)
    cfg.input.read_threads, cfg.input.prefetch_batches = threads, ahead
    it = pipeline.train_iterator(src, cfg)
    next(it)
    deadline = time.time() + 2.0           # let the reading thread fill its buffer
    while time.time() < deadline and src.reads < 2 * (1 + ahead):
      time.sleep(0.01)
    time.sleep(0.2)
    assert 2 <= src.reads <= 2 * (2 + ahead), (threads, ahead, src.reads)   # grain: 500 batches

def test_batch_files_name_the_shards_of_each_steps_batch(tiny):
  src = _Src(10)
  src.paths, src.offsets = ['a.npz', 'b.npz'], np.array([0, 4, 10])     # two shards: 4 + 6
  cfg = _cfg(tiny, 3, seed=2)
  it = pipeline.train_iterator(src, cfg)
  for step in range(1, 6):                            # across an epoch boundary (10 / 3)
    ids = _ids(next(it))
    want = {}
    for i in ids:
      want.setdefault('a.npz' if i < 4 else 'b.npz', []).append(i if i < 4 else i - 4)
    assert pipeline.batch_files(src, cfg, step) == [f'{p}: samples {sorted(v)}'
                                                    for p, v in sorted(want.items())]


def test_joint_steps_take_consecutive_batches_and_name_their_files(tiny):
  """train.joint_batch_size = 2 x batch_size: after the pre-training steps each step takes the
  next two pipeline batches, concatenated in order; batch_files names the same samples."""
  src = _Src(10)
  src.paths, src.offsets = ['a.npz', 'b.npz'], np.array([0, 4, 10])
  cfg = _cfg(tiny, 3, seed=1)
  cfg.train.joint_batch_size = 6
  plain = pipeline.train_iterator(src, cfg)
  flat = [_ids(next(plain)) for _ in range(2 + 2 * 3)]          # 2 pre-training + 3 joint steps
  it = pipeline.train_iterator(src, cfg)
  for step in range(1, 6):
    stage = 'pretrain' if step <= 2 else 'joint'
    ids = _ids(pipeline.next_batch(it, cfg, stage))
    want = flat[step - 1] if step <= 2 else flat[2 * step - 4] + flat[2 * step - 3]
    assert ids == want, step
    files = {}
    for i in ids:
      files.setdefault('a.npz' if i < 4 else 'b.npz', []).append(i if i < 4 else i - 4)
    assert pipeline.batch_files(src, cfg, step, pretrain_steps=2) == [
        f'{p}: samples {sorted(v)}' for p, v in sorted(files.items())]


def test_epochs_count_joint_steps_of_the_joint_batch(tiny):
  from jaxplan.train.state import resolve_steps
  cfg = _cfg(tiny, 4)
  cfg.train.num_steps, cfg.train.num_epochs, cfg.train.pretrain_epochs = -1, 3.0, 1.0
  assert resolve_steps(cfg, 40) == (30, 10)               # 10 steps an epoch in both stages
  cfg.train.joint_batch_size = 8
  assert resolve_steps(cfg, 40) == (20, 10)               # then 5 joint steps an epoch


def test_processes_read_disjoint_parts_of_the_same_global_batch(tiny):
  src = _Src(12)
  whole = pipeline.train_iterator(src, _cfg(tiny, 4), process_index=0, process_count=1)
  parts = [pipeline.train_iterator(src, _cfg(tiny, 4), process_index=i, process_count=2)
           for i in range(2)]
  for _ in range(4):
    g = _ids(next(whole))
    p0, p1 = (_ids(next(p)) for p in parts)
    assert len(p0) == len(p1) == 2 and p0 + p1 == g


def test_eval_batches_cover_the_split_once_with_a_mask():
  src = _Src(7)
  got, masks = [], []
  for arrays, valid in pipeline.eval_batches(src, 3):
    got += [i for i, v in zip(_ids(arrays), valid) if v]
    masks.append(valid)
  assert got == list(range(7)) and [m.sum() for m in masks] == [3, 3, 1]


def test_checkpoints_keep_latest_and_best(tmp_path):
  ck = Checkpoints(str(tmp_path / 'ck'), keep=2, async_save=False)
  state = {'w': np.arange(3.0)}
  for step, loss in ((1, 5.0), (2, 1.0), (3, 4.0), (4, 3.0), (5, 6.0)):
    ck.save(step, {'w': state['w'] + step}, {'next_index': step}, loss)
  ck.wait()
  assert sorted(ck.manager.all_steps()) == [2, 4, 5]        # best (loss 1.0) + latest 2
  assert ck.best_step() == 2
  restored, data, step = ck.restore(state, step=4)
  np.testing.assert_array_equal(restored['w'], state['w'] + 4)
  assert data == {'next_index': 4} and step == 4
  ck.close()


@pytest.mark.parametrize('damage', ['truncate', 'metadata'])
def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_intact_one(tmp_path, capfd, damage):
  import os
  from jaxplan.train.checkpoint import CheckpointError
  d = tmp_path / 'ck'
  ck = Checkpoints(str(d), keep=3, async_save=False)
  state = {'w': np.arange(300.0)}
  for step in (1, 2, 3):
    ck.save(step, {'w': state['w'] + step}, {'next_index': step}, float(step))
  ck.wait()
  ck.close()

  def spoil(step):
    files = [os.path.join(r, f) for r, _, fs in os.walk(d / str(step)) for f in fs]
    if damage == 'metadata':
      for f in files:
        if os.path.basename(f) == '_METADATA':
          os.remove(f)
    else:                                          # the array data files of the state
      for f in files:
        if os.path.basename(os.path.dirname(f)) == 'd':
          with open(f, 'r+b') as fh:
            fh.truncate(os.path.getsize(f) // 3)
  spoil(3)
  ck = Checkpoints(str(d), keep=3, async_save=False)
  restored, data, step = ck.restore(state)
  assert step == 2 and data == {'next_index': 2}
  np.testing.assert_array_equal(restored['w'], state['w'] + 2)
  err = capfd.readouterr().err
  assert 'checkpoint step 3 is damaged' in err and len(err.strip().splitlines()) == 1
  ck.close()
  spoil(2)
  spoil(1)
  ck = Checkpoints(str(d), keep=3, async_save=False)
  with pytest.raises(CheckpointError, match=r'no intact checkpoint \(damaged steps: \[3, 2, 1\]'):
    ck.restore(state)
  ck.close()


def _copy_shard(tiny, tmp_path, name='a.npz'):
  import shutil
  d = tmp_path / 'shards'
  d.mkdir(exist_ok=True)
  shutil.copy(tiny['train_src'].paths[0], d / name)
  return d, d / name


def _shapes(tiny):
  from jaxplan.data.features import FeatureConfig
  from jaxplan.data.shards import expected_shapes
  return expected_shapes(FeatureConfig.from_config(tiny['cfg'].data))


def test_bad_shards_are_refused_at_open_naming_the_file(tiny, tmp_path):
  """Truncated, corrupted inside, of another shape, or with NaN where valid: each stops the
  source when it opens, with the file (and field / sample) named; NaN where masked is fine."""
  from jaxplan.data.shards import ShardError
  shapes = _shapes(tiny)
  d, p = _copy_shard(tiny, tmp_path)
  assert len(pipeline.ShardSource(str(d), shapes=shapes)) > 0
  good = p.read_bytes()
  p.write_bytes(good[:len(good) // 2])                            # truncated
  with pytest.raises(ShardError, match=f'{p}: unreadable shard'):
    pipeline.ShardSource(str(d), shapes=shapes)
  bad = bytearray(good)                                           # a byte flipped inside
  i = len(bad) // 3
  bad[i] ^= 0xFF
  p.write_bytes(bytes(bad))
  with pytest.raises(ShardError, match=str(p)):
    pipeline.ShardSource(str(d), shapes=shapes)
  p.write_bytes(good)
  arrays = dict(np.load(p))
  np.savez(p, **{**arrays, 'agents': arrays['agents'][:, :, :5]})  # another history length
  with pytest.raises(ShardError, match="field 'agents' has per-sample shape"):
    pipeline.ShardSource(str(d), shapes=shapes)
  nan = {**arrays, 'agents': arrays['agents'].copy()}
  nan['agents'][0, 0, -1, 0] = np.nan                             # the EV, valid now
  np.savez(p, **nan)
  with pytest.raises(ShardError, match=r"non-finite 'agents' where valid \(sample 0"):
    pipeline.ShardSource(str(d), shapes=shapes)
  masked = {**arrays, 'agents': arrays['agents'].copy()}
  pad = ~arrays['agents_valid']
  masked['agents'][pad] = np.nan                                  # NaN only where invalid
  np.savez(p, **masked)
  assert len(pipeline.ShardSource(str(d), shapes=shapes)) == len(arrays['speed_limit'])


def test_an_interrupted_write_leaves_no_file_the_reader_takes(tiny, tmp_path, monkeypatch):
  from jaxplan.data import shards
  d, p = _copy_shard(tiny, tmp_path)
  samples = [read_shard(p)]

  def boom(*a, **k):
    raise KeyboardInterrupt
  monkeypatch.setattr(np, 'savez_compressed', boom)
  with pytest.raises(KeyboardInterrupt):
    write_shard(d / 'b.npz', [type(samples[0])(**{f: getattr(samples[0], f)[0] for f in FIELDS})])
  monkeypatch.undo()
  left = sorted(x.name for x in d.iterdir())
  assert 'b.npz' not in left and all(not n.endswith('.npz') or n == 'a.npz' for n in left), left
  assert len(pipeline.ShardSource(str(d))) == len(read_shard(p).speed_limit)
  assert shards.PARTIAL


def test_after_a_failed_restore_only_closed_loop_stragglers_are_silenced(monkeypatch, capsys):
  """orbax's reads still in flight after a damaged restore each report 'Event loop is closed'
  through sys.unraisablehook (hundreds of tracebacks, measured by bench/reliability.py); those
  and only those are dropped."""
  import sys
  import types
  seen = []
  monkeypatch.setattr(sys, 'unraisablehook', lambda a: seen.append(str(a.exc_value)))
  monkeypatch.setattr(sys, 'excepthook', lambda *a: seen.append(str(a[1])))
  Checkpoints._silence_stragglers()
  Checkpoints._silence_stragglers()                        # idempotent: one filter, not two
  args = lambda e: types.SimpleNamespace(exc_value=e, exc_type=type(e), exc_traceback=None,
                                         err_msg=None, object=None)
  sys.unraisablehook(args(RuntimeError('Event loop is closed')))
  sys.unraisablehook(args(RuntimeError('something else')))
  sys.unraisablehook(args(ValueError('Event loop is closed')))
  sys.excepthook(RuntimeError, RuntimeError('Event loop is closed'), None)
  assert seen == ['something else', 'Event loop is closed']
