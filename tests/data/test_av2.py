import glob
import os
import shutil

import numpy as np
import pytest

from jaxplan.batch import collate
from jaxplan.data.av2 import load_av2
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.scene import HEADING, PEDESTRIAN, UNSET, VEHICLE

REAL = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data', 'real', 'av2')
DIRS = sorted(glob.glob(os.path.join(REAL, '*', '')))
pytestmark = pytest.mark.skipif(not DIRS, reason='../shared/data/real/av2 absent')


def test_av2_scenario_parses_to_the_documented_counts():
  sc = load_av2(DIRS[0])
  assert sc.scenario_id == '0a1e6f0a-1817-4a98-b02e-db8c9327d151'
  assert sc.tracks.shape == (58, 110, 10) and int(sc.valid.sum()) == 2434
  assert len(sc.lanes) == 71 and len(sc.crosswalks) == 6
  assert sc.dropped == {'dangling_ids': 17}          # 8 successors + 9 predecessors outside the crop
  assert sc.valid[sc.sdc_index].all()                # the AV track has all 110 states
  types = sc.tracks[:, 0, 9].astype(int)
  # 32 vehicles, 12 pedestrians; static / background / riderless bicycles become type 0 obstacles
  assert (np.sum(types == VEHICLE), np.sum(types == PEDESTRIAN), np.sum(types == UNSET)) == (32, 12, 14)
  h = sc.tracks[..., HEADING][sc.valid]
  assert h.min() >= -np.pi and h.max() < np.pi
  samples = make_samples(sc, FeatureConfig())
  assert len(samples) == 5 and collate(samples).agents.shape == (5, 11, 20, 5)


def test_missing_map_file_is_named(tmp_path):
  for f in glob.glob(os.path.join(DIRS[0], '*.parquet')):
    shutil.copy(f, tmp_path)
  with pytest.raises(ValueError, match='expected one scenario_.*parquet and one log_map_archive'):
    load_av2(str(tmp_path))


def _copy(tmp_path):
  d = tmp_path / 'scn'
  shutil.copytree(DIRS[0], d)
  return d, glob.glob(str(d / '*.parquet'))[0], glob.glob(str(d / '*.json'))[0]


def test_bad_av2_inputs_are_clear_errors_naming_the_file(tmp_path):
  import json

  import pyarrow.parquet as pq
  d, parquet, mapf = _copy(tmp_path)
  table = pq.read_table(parquet)
  pq.write_table(table.slice(0, 0), parquet)                        # 0 rows
  with pytest.raises(ValueError, match=f'{parquet}: the scenario has no rows'):
    load_av2(str(d))
  rows = table.slice(0, 5)
  import pyarrow as pa
  pq.write_table(pa.concat_tables([table, rows]), parquet)          # duplicate rows
  with pytest.raises(ValueError, match=f'{parquet}: 5 duplicate .track_id, timestep. rows'):
    load_av2(str(d))
  pq.write_table(table, parquet)
  text = open(mapf).read()
  for bad in ('', text[:len(text) // 2]):                           # empty / truncated JSON
    open(mapf, 'w').write(bad)
    with pytest.raises(ValueError, match=f'{mapf}: not a valid map JSON'):
      load_av2(str(d))
  amap = json.loads(text)
  lane = next(iter(amap['lane_segments']))
  del amap['lane_segments'][lane]['centerline']
  open(mapf, 'w').write(json.dumps(amap))
  with pytest.raises(ValueError, match=f'{mapf}: lane segment {lane} has no centerline'):
    load_av2(str(d))
