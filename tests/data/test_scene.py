import dataclasses

import numpy as np
import pytest

from jaxplan.data.scene_io import load_scene, save_scene
from jaxplan.data.synthetic import generate_scene
from jaxplan.scene import HEADING, Lane, Scene, X
from tests.data.scenes import scene_from_tracks, straight_lanes, track

S = 80


def _ev():
  return track(np.linspace(-20, 40, S), np.zeros(S), speed=7.5)


def test_nan_on_a_valid_step_names_the_field_and_track():
  bad = _ev()
  bad[5, X] = np.nan
  with pytest.raises(ValueError, match=r'tracks.*non-finite x.*track 1.*step 5'):
    scene_from_tracks([_ev(), bad])
  # ... but NaN on an invalid step is fine
  ok = _ev()
  ok[5, X] = np.nan
  ok[5, 8] = 0.0
  scene_from_tracks([_ev(), ok])


def test_duplicate_ids_and_short_lanes_are_rejected_or_dropped_with_counts():
  tr = np.stack([_ev(), _ev()])
  with pytest.raises(ValueError, match='track_ids has duplicates'):
    Scene(tracks=tr, track_ids=np.array([3, 3]), sdc_index=0, dt=0.1, current_index=19)
  lanes = straight_lanes()
  with pytest.raises(ValueError, match='lanes has duplicate ids'):
    scene_from_tracks([_ev()], lanes=lanes + [lanes[0]])
  one_point = Lane(id=99, polyline=np.zeros((1, 2)), speed_limit=5.0, successors=(1,))
  with pytest.raises(ValueError, match=r'lane 99 polyline must be \[P >= 2, 2\]'):
    scene_from_tracks([_ev()], lanes=lanes + [one_point])
  dangling = dataclasses.replace(lanes[0], successors=(2, 777, 778))
  built = Scene.build(tracks=tr[:1], track_ids=np.array([1]), sdc_index=0, dt=0.1,
                      current_index=19, lanes=[dangling] + lanes[1:] + [one_point])
  assert built.dropped == {'one_point_lanes': 1, 'dangling_ids': 2}
  assert built.lane_by_id()[lanes[0].id].successors == (2,)
  assert 99 not in built.lane_by_id()


def test_headings_are_wrapped_on_construction():
  tr = _ev()
  tr[:, HEADING] = np.linspace(-7, 7, S)
  sc = scene_from_tracks([tr])
  assert np.all(sc.tracks[0, :, HEADING] >= -np.pi) and np.all(sc.tracks[0, :, HEADING] < np.pi)
  np.testing.assert_allclose(np.cos(sc.tracks[0, :, HEADING]), np.cos(tr[:, HEADING]), atol=1e-12)


def test_npz_round_trip(tmp_path):
  sc = generate_scene(3)
  path = tmp_path / 'scene.npz'
  save_scene(path, sc)
  back = load_scene(path)
  np.testing.assert_array_equal(back.tracks, sc.tracks)
  assert back.scenario_id == sc.scenario_id and back.sdc_index == sc.sdc_index
  assert [l.id for l in back.lanes] == [l.id for l in sc.lanes]
  for a, b in zip(back.lanes, sc.lanes):
    np.testing.assert_array_equal(a.polyline, b.polyline)
    assert (a.successors, a.predecessors, a.left, a.right) == (b.successors, b.predecessors, b.left, b.right)
  assert len(back.crosswalks) == len(sc.crosswalks)
  with pytest.raises(ValueError, match='not a jaxplan scene file'):
    np.savez(tmp_path / 'other.npz', foo=np.zeros(2))
    load_scene(tmp_path / 'other.npz')
