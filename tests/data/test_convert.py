import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bench.reliability import child_pids, is_alive
from jaxplan.batch import collate
from jaxplan.data.convert import main as convert_main
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.shards import read_shard
from jaxplan.data.synthetic import generate_scene

REAL = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data', 'real')


def _shapes(b):
  return {k: np.asarray(getattr(b, k)).shape[1:] for k in b.__dataclass_fields__}


@pytest.fixture(scope='module')
def synthetic_shapes():
  return _shapes(collate(make_samples(generate_scene(0), FeatureConfig())))


@pytest.mark.skipif(not os.path.isdir(REAL), reason='../shared/data/real absent')
def test_real_data_converts_to_shards_shaped_like_synthetic(tmp_path, synthetic_shapes):
  out = tmp_path / 'womd'
  total = convert_main(['--source', 'womd', '--input', os.path.join(REAL, 'waymo', '*.tfrecord'),
                        '--out', str(out)])
  assert (total['scenes'], total['samples'], len(total['skipped'])) == (1, 3, 1)
  assert 'tf_example' in total['skipped'][0]
  shard = read_shard(out / 'motion_data_one_scenario.tfrecord.npz')
  assert _shapes(shard) == synthetic_shapes and shard.agents.shape[0] == 3
  assert json.load(open(out / 'summary.json'))['samples'] == 3
  again = convert_main(['--source', 'womd', '--input', os.path.join(REAL, 'waymo', '*.tfrecord'),
                        '--out', str(out)])
  assert again['run']['resumed'] == 2 and again['run']['scenes'] == 0   # both done: skipped
  assert again['scenes'] == 1 and json.load(open(out / 'summary.json'))['samples'] == 3
  av = convert_main(['--source', 'av2', '--input', os.path.join(REAL, 'av2', '*'),
                     '--out', str(tmp_path / 'av2')])
  assert (av['scenes'], av['samples']) == (1, 5)
  shard = read_shard(glob.glob(str(tmp_path / 'av2' / '*.npz'))[0])
  assert _shapes(shard) == synthetic_shapes


def test_synthetic_conversion_and_bad_input(tmp_path, synthetic_shapes):
  total = convert_main(['--source', 'synthetic', '--num', '3', '--seed', '0', '--out', str(tmp_path)])
  assert total['scenes'] == 3 and total['samples'] == 9
  b = read_shard(glob.glob(str(tmp_path / 'synthetic_*.npz'))[0])
  assert _shapes(b) == synthetic_shapes
  with pytest.raises(SystemExit):
    convert_main(['--source', 'womd', '--input', str(tmp_path / 'nothing*'), '--out', str(tmp_path)])


def test_summary_accumulates_over_resumes_and_runs(tmp_path):
  out = str(tmp_path / 'out')
  first = convert_main(['--source', 'synthetic', '--num', '2', '--seed', '0', '--out', out])
  again = convert_main(['--source', 'synthetic', '--num', '2', '--seed', '0', '--out', out])
  assert again['run'] == {'inputs': 1, 'converted': 0, 'resumed': 1, 'scenes': 0, 'samples': 0}
  assert (again['scenes'], again['samples']) == (first['scenes'], first['samples']) == (2, 6)
  more = convert_main(['--source', 'synthetic', '--num', '1', '--seed', '5', '--out', out])
  assert (more['run']['scenes'], more['scenes'], more['samples']) == (1, 3, 9)
  on_disk = json.load(open(os.path.join(out, 'summary.json')))
  assert (on_disk['inputs'], on_disk['scenes'], on_disk['samples']) == (2, 3, 9)


def test_empty_input_is_reported_and_redone_once_it_changes(tmp_path):
  empty = tmp_path / 'empty.tfrecord'
  empty.write_bytes(b'')
  out = str(tmp_path / 'out')
  total = convert_main(['--source', 'womd', '--input', str(empty), '--out', out])
  assert total['scenes'] == 0 and total['skipped'] == [f'{empty}: empty file (0 bytes)']
  assert json.load(open(os.path.join(out, 'summary.json')))['skipped'] == total['skipped']
  assert convert_main(['--source', 'womd', '--input', str(empty), '--out', out])['run'][
      'resumed'] == 1
  empty.write_bytes(b'\x00' * 5)                       # changed: converted again (and named)
  total = convert_main(['--source', 'womd', '--input', str(empty), '--out', out])
  assert total['run']['converted'] == 1 and 'truncated header' in total['skipped'][0]


def test_unwritable_output_fails_before_parsing(tmp_path, monkeypatch, capsys):
  from jaxplan.data import convert
  blocker = tmp_path / 'a_file'
  blocker.write_text('x')
  parsed = []
  monkeypatch.setattr(convert, 'convert_one', lambda job: parsed.append(job))
  with pytest.raises(SystemExit) as e:
    convert_main(['--source', 'synthetic', '--num', '1', '--out', str(blocker / 'out')])
  err = capsys.readouterr().err.strip().splitlines()
  assert e.value.code == 2 and not parsed
  assert len(err) == 1 and 'cannot write to the output folder' in err[0] and 'a_file' in err[0]


@pytest.mark.skipif(not os.path.isdir('/proc'), reason='needs /proc to find the pool workers')
def test_sigterm_to_the_parent_stops_its_workers(tmp_path):
  proc = subprocess.Popen([sys.executable, '-m', 'jaxplan.data.convert', '--source', 'synthetic',
                           '--num', '2000', '--workers', '2', '--out', str(tmp_path / 'out')],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 120
  workers = []
  while len(workers) < 2 and time.time() < deadline and proc.poll() is None:
    time.sleep(0.5)
    workers = [k for k in child_pids(proc.pid)
               if 'spawn_main' in open(f'/proc/{k}/cmdline').read()]
  assert len(workers) == 2, 'the pool workers never started'
  time.sleep(2)                                           # both are converting now
  proc.send_signal(signal.SIGTERM)
  assert proc.wait(timeout=60) == 128 + signal.SIGTERM
  deadline = time.time() + 20
  while any(is_alive(w) for w in workers) and time.time() < deadline:
    time.sleep(0.2)
  survivors = [w for w in workers if is_alive(w)]
  for w in survivors:                                     # never leave them running
    os.kill(w, signal.SIGKILL)
  assert not survivors, 'pool workers outlived their parent'


def test_a_risk_mixed_training_pool_holds_the_risk_windows(tmp_path):
  """input.risk_share 1: every training scene of the pool is its risk scene (`pool_scene`), in a
  folder of its own; validation stays default traffic."""
  from jaxplan.data import pipeline, risk
  from tests.train import tiny_config
  cfg = tiny_config.get_config()
  cfg.input.cache_dir = str(tmp_path)
  cfg.input.train_scenes, cfg.input.workers = 2, 1
  cfg.input.val_scenes = 1
  plain = pipeline.synthetic_pool(cfg, 'train', progress=False)
  plain_val = pipeline.synthetic_pool(cfg, 'val', progress=False)
  cfg.input.risk_share, cfg.input.risk_ps, cfg.input.risk_families = 1.0, (0.5,), ('lead_brake',)
  mixed = pipeline.synthetic_pool(cfg, 'train', progress=False)
  assert mixed != plain
  assert pipeline.synthetic_pool(cfg, 'val', progress=False) == plain_val
  fcfg = FeatureConfig.from_config(cfg.data)
  want = [s for seed in (cfg.input.scene_seed, cfg.input.scene_seed + 1)
          for s in make_samples(risk.generate_risk_scene('lead_brake', seed, 0.5), fcfg)]
  src = pipeline.ShardSource(mixed)
  assert len(src) == len(want)
  got = sorted(np.asarray(src[i]['agents']).tobytes() for i in range(len(src)))
  assert got == sorted(np.asarray(w.agents, np.float32).tobytes() for w in want)
