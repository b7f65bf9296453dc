import os

import numpy as np
import pytest

from jaxplan.batch import collate
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.synthetic import generate_scene
from jaxplan.data.tfrecord import TFRecordError, read_records, write_records
from jaxplan.data.womd import WomdFormatError, load_womd, parse_scenario, scene_to_scenario_bytes
from jaxplan.scene import HEADING, VALID

REAL = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data', 'real', 'waymo')
needs_real = pytest.mark.skipif(not os.path.isdir(REAL), reason='../shared/data/real/waymo absent')


@pytest.fixture(scope='module')
def real_scene():
  return next(load_womd(os.path.join(REAL, 'motion_data_one_scenario.tfrecord')))


@needs_real
def test_real_scenario_parses_to_the_documented_counts(real_scene):
  sc = real_scene
  assert sc.scenario_id == '637f20cafde22ff8'
  assert sc.tracks.shape == (83, 91, 10) and sc.current_index == 10 and sc.dt == 0.1
  assert int(sc.valid.sum()) == 4596 and int(sc.valid[:, 10].sum()) == 50
  assert sc.sdc_index == 82 and int(sc.track_ids[82]) == 2406
  types = sc.tracks[:, 0, 9].astype(int)
  assert (np.sum(types == 1), np.sum(types == 2), np.sum(types == 3)) == (70, 10, 3)
  assert len(sc.crosswalks) == 4
  # 199 lanes of which one has a single point: dropped and counted, with its one edge
  assert len(sc.lanes) == 198 and sc.dropped.get('one_point_lanes') == 1
  h = sc.tracks[..., HEADING][sc.valid]
  assert h.min() >= -np.pi and h.max() < np.pi
  lanes = sc.lane_by_id()
  for lane in sc.lanes:           # every successor edge is mirrored by a predecessor edge
    for s in lane.successors:
      assert lane.id in lanes[s].predecessors
  assert len(sc.signals) == 12


@needs_real
def test_real_scenario_builds_samples_and_route_on_lanes(real_scene):
  samples = make_samples(real_scene, FeatureConfig())
  b = collate(samples)
  assert b.agents.shape[1:] == (11, 20, 5) and b.lanes_valid.sum() > 0
  route = np.asarray(b.route[0])
  k = np.argmin(np.linalg.norm(route[:, :2], axis=1))
  assert np.linalg.norm(route[k, :2]) < 2.0          # the route passes by the EV


@needs_real
def test_tf_example_file_is_refused_clearly():
  with pytest.raises(WomdFormatError, match=r'tf.train.Example .*tf_example.*not a Scenario'):
    list(load_womd(os.path.join(REAL, 'motion_data_one_example.tfrecord')))


def test_round_trip_through_our_writer(tmp_path):
  sc = generate_scene(2)
  path = tmp_path / 'one.tfrecord'
  write_records(path, [scene_to_scenario_bytes(sc)])
  back = next(load_womd(path))
  valid = sc.valid
  np.testing.assert_array_equal(back.valid, valid)
  np.testing.assert_allclose(back.tracks[..., :2][valid], sc.tracks[..., :2][valid], atol=1e-9)
  np.testing.assert_allclose(back.tracks[..., 3:8][valid], sc.tracks[..., 3:8][valid], atol=1e-4)
  np.testing.assert_allclose(np.cos(back.tracks[..., HEADING][valid]),
                             np.cos(sc.tracks[..., HEADING][valid]), atol=1e-5)
  assert [l.id for l in back.lanes] == [l.id for l in sc.lanes]
  for a, b in zip(back.lanes, sc.lanes):
    np.testing.assert_allclose(a.polyline, b.polyline)
    assert (a.successors, a.predecessors, a.left, a.right) == (b.successors, b.predecessors, b.left, b.right)
    assert abs(a.speed_limit - b.speed_limit) < 1e-9
  assert len(back.crosswalks) == len(sc.crosswalks)


def test_corrupt_record_names_file_and_record(tmp_path):
  path = tmp_path / 'two.tfrecord'
  write_records(path, [scene_to_scenario_bytes(generate_scene(1)), b'not a proto at all \xff\xff'])
  with pytest.raises(WomdFormatError, match=r'two.tfrecord: record 1: not a WOMD Scenario'):
    list(load_womd(path))
  raw = bytearray(path.read_bytes())
  raw[40] ^= 0xFF
  path.write_bytes(bytes(raw))
  with pytest.raises(TFRecordError, match=r'two.tfrecord: record 0 at byte 0: data CRC'):
    list(load_womd(path))


@needs_real
def test_boundaries_and_stop_signs_survive_both_formats(real_scene, tmp_path):
  from jaxplan.data.scene_io import load_scene, save_scene
  sc = real_scene
  # 59 road lines + 28 road edges, one of them a single point (dropped, counted); 8 stop signs
  assert len(sc.boundaries) == 86 and sc.dropped['short_boundaries'] == 1
  assert sum(b.type > 8 for b in sc.boundaries) == 28 and len(sc.stop_signs) == 8
  save_scene(tmp_path / 's.npz', sc)
  for back in (load_scene(tmp_path / 's.npz'), parse_scenario(scene_to_scenario_bytes(sc))):
    assert [(b.id, b.type) for b in back.boundaries] == [(b.id, b.type) for b in sc.boundaries]
    for a, b in zip(back.boundaries, sc.boundaries):
      np.testing.assert_allclose(a.polyline, b.polyline)
    assert [s.lanes for s in back.stop_signs] == [s.lanes for s in sc.stop_signs]
    np.testing.assert_allclose([s.position for s in back.stop_signs],
                               [s.position for s in sc.stop_signs])


@needs_real
def test_speed_limit_is_the_routes_maximum_and_never_an_unknown_zero(real_scene):
  """WOMD lanes may carry speed_limit_mph = 0 (unknown; one in the shared sample). The nearest
  lane's limit used to become the EV's, so such a lane under the EV made it stop. Now the limit
  is the maximum over the lanes on the route ahead, zeros ignored, with a documented default."""
  import dataclasses
  from jaxplan.data.features import prepare
  cfg = FeatureConfig()
  assert any(lane.speed_limit == 0 for lane in real_scene.lanes)
  base = make_samples(real_scene, cfg)
  assert all(s.speed_limit > 0 for s in base)
  # the lane under the EV at the first window's current step gets an unknown limit of 0
  prep = prepare(real_scene, cfg)
  t = cfg.history - 1                                    # the first window
  ev = real_scene.tracks[real_scene.sdc_index, t, :2]
  g = prep.graph
  under = g.lane_id[int(np.argmin(np.min(np.linalg.norm(g.points - ev, axis=-1), -1)))]
  lanes = [dataclasses.replace(l, speed_limit=0.0) if l.id == under else l for l in real_scene.lanes]
  zeroed = dataclasses.replace(real_scene, lanes=lanes)
  got = make_samples(zeroed, cfg)[0].speed_limit
  assert got > 5.0, got                                  # from the route's other lanes
  # with every lane unknown, the default
  none = dataclasses.replace(real_scene, lanes=[dataclasses.replace(l, speed_limit=0.0)
                                                for l in real_scene.lanes])
  assert make_samples(none, cfg)[0].speed_limit == pytest.approx(cfg.default_speed_limit)
  # the maximum over the route ahead, not the lane under the EV: raise one lane far ahead
  route = prep.route_line
  far = route[np.argmin(np.abs(np.linalg.norm(route - ev, axis=1) - 60.0))]
  far_id = g.lane_id[int(np.argmin(np.min(np.linalg.norm(g.points - far, axis=-1), -1)))]
  fast = dataclasses.replace(real_scene, lanes=[
      dataclasses.replace(l, speed_limit=30.0) if l.id == far_id else l for l in real_scene.lanes])
  assert make_samples(fast, cfg)[0].speed_limit == pytest.approx(30.0)
