import glob
import json
import os

import numpy as np
import pytest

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
  assert again['resumed'] == 1 and again['scenes'] == 0            # finished shards are skipped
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
