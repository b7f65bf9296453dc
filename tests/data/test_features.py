import dataclasses

import numpy as np
import pytest

from jaxplan.batch import collate
from jaxplan.data.features import FeatureConfig, Frame, make_sample, make_samples, prepare, window_indices
from jaxplan.data.lane_graph import LEFT, PREDECESSOR, RIGHT, SUCCESSOR, build_lane_graph
from jaxplan.data.route import route_polyline
from jaxplan.data.synthetic import generate_scene
from jaxplan.scene import VALID, X, Y
from tests.data.scenes import scene_from_tracks, straight_lanes, track

S = 80
CFG = FeatureConfig(num_agents=4)


def test_frame_round_trip():
  rng = np.random.default_rng(0)
  for _ in range(20):
    f = Frame(*rng.uniform(-1e3, 1e3, 2), rng.uniform(-np.pi, np.pi))
    pts = rng.uniform(-200, 200, (50, 2)) + f.origin
    np.testing.assert_allclose(f.to_world(f.points(pts)), pts, atol=1e-6)
    # the EV itself maps to the origin with heading 0
    np.testing.assert_allclose(f.points(f.origin), 0.0, atol=1e-9)
    assert abs(float(f.angles(f.heading))) < 1e-12


def _hand_scene():
  ev = track(np.linspace(-20, 40, S), np.zeros(S), speed=7.5)
  others = []
  for dx in (30.0, 5.0, -12.0, 50.0, 8.0, 70.0):        # distances from the EV at t=19 vary
    others.append(track(np.linspace(-20, 40, S) + dx, np.full(S, -3.5), speed=7.5))
  gone = track(np.linspace(-20, 40, S) + 2.0, np.full(S, -3.5), speed=7.5)
  gone[19:, VALID] = 0.0                                 # nearest of all, but invalid at t
  late = track(np.linspace(-20, 40, S) + 3.0, np.full(S, -7.0), speed=7.5)
  late[:19, VALID] = 0.0                                 # appears exactly at t: one valid step
  return scene_from_tracks([ev] + others + [gone, late], lanes=straight_lanes(n=3))


def test_nearest_agents_and_masks():
  sc = _hand_scene()
  s = make_sample(sc, 19, CFG)
  # nearest valid at t by distance: (+5, -3.5) 6.1 m, late (+3, -7) 7.6 m, (+8, -3.5) 8.7 m,
  # (-12, -3.5) 12.5 m; 'gone' (2 m away) is not valid at t and must not be picked.
  ev_x = sc.tracks[0, 19, X]
  got = s.agents[1:, -1, :2]
  np.testing.assert_allclose(got, [[5.0, -3.5], [3.0, -7.0], [8.0, -3.5], [-12.0, -3.5]], atol=1e-9)
  assert s.agents_valid[0].all() and s.agents_valid[1].all()
  # 'late' has exactly one valid history step (the current one); the rest are masked and zero
  assert s.agents_valid[2].sum() == 1 and s.agents_valid[2, -1]
  assert np.all(s.agents[2, :-1] == 0)
  # the EV sits at the origin facing +x, the future is in the same frame
  np.testing.assert_allclose(s.agents[0, -1, :3], 0.0, atol=1e-9)
  np.testing.assert_allclose(s.future[0, :, 0], np.linspace(-20, 40, S)[20:70] - ev_x, atol=1e-6)
  # fewer agents than slots: padding is masked everywhere
  few = make_sample(sc, 19, dataclasses.replace(CFG, num_agents=10))
  assert few.agents_valid[8:].sum() == 0 and few.future_valid[8:].sum() == 0
  assert np.all(few.agents_type[8:] == 0)


def test_lane_segmentation_keeps_length_and_connectivity():
  sc = generate_scene(2, layout='junction4')
  g = build_lane_graph(sc.lanes, 10.0, 10)
  for lane in sc.lanes:
    nodes = np.where(g.lane_id == lane.id)[0]
    seg_len = np.sum(np.linalg.norm(np.diff(g.points[nodes], axis=1), axis=-1))
    assert abs(seg_len - lane.length) < 0.05 * max(1.0, lane.length / 10)   # chord vs arc
    np.testing.assert_allclose(g.s1[nodes][-1], lane.length, rtol=1e-9)
  ii, jj = np.nonzero(g.edges == SUCCESSOR)
  assert len(ii) > 0
  np.testing.assert_allclose(g.points[ii, -1], g.points[jj, 0], atol=1e-6)   # end joins start
  np.testing.assert_array_equal(g.edges.T == PREDECESSOR, g.edges == SUCCESSOR)
  # every lane successor relation appears as an edge between its end and start nodes
  for lane in sc.lanes:
    last = np.where(g.lane_id == lane.id)[0][-1]
    for succ in lane.successors:
      first = np.where(g.lane_id == succ)[0][0]
      assert g.edges[last, first] == SUCCESSOR
  # left / right edges join nodes one lane width apart
  straight = generate_scene(5, layout='straight')
  g2 = build_lane_graph(straight.lanes, 10.0, 10)
  li, lj = np.nonzero((g2.edges == LEFT) | (g2.edges == RIGHT))
  assert len(li) > 0
  gap = np.linalg.norm(g2.points[li, 5] - g2.points[lj, 5], axis=-1)
  np.testing.assert_allclose(gap, 3.5, atol=0.6)


def _route_world(sc):
  return route_polyline(sc)


def test_route_follows_the_lanes_of_the_log_and_ignores_speed():
  for seed in (2, 8, 12):
    sc = generate_scene(seed, layout='junction4')
    line = _route_world(sc)
    pts = np.concatenate([l.polyline for l in sc.lanes])
    d_lane = np.min(np.linalg.norm(line[:, None] - pts[None, ::2], axis=-1), 1)
    assert np.mean(d_lane < 0.6) > 0.95          # the route is made of lane centre lines
    ev = sc.tracks[0][sc.valid[0]][:, [X, Y]]
    d_ev = np.min(np.linalg.norm(ev[:, None] - line[None], axis=-1), 1)
    assert d_ev.max() < 1.0                       # and it passes where the EV drove
    # Re-time the EV along the same path (slower, then faster): same lanes, same route.
    warped = sc.tracks.copy()
    s_new = np.linspace(0, 1, sc.num_steps) ** 1.7 * (sc.num_steps - 1)
    for c in (X, Y):
      warped[0, :, c] = np.interp(s_new, np.arange(sc.num_steps), sc.tracks[0, :, c])
    sc2 = dataclasses.replace(sc, tracks=warped)
    np.testing.assert_allclose(_route_world(sc2), line, atol=1e-9)


def test_sample_shapes_windows_and_collate():
  sc = generate_scene(4)
  cfg = FeatureConfig()
  assert window_indices(sc, cfg) == [19, 29, 39]
  samples = make_samples(sc, cfg)
  b = collate(samples)
  assert b.agents.shape == (3, 11, 20, 5) and b.future.shape == (3, 11, 50, 5)
  assert b.lanes.shape == (3, 64, 10, 5) and b.lane_edges.shape == (3, 64, 64)
  assert b.route.shape == (3, 200, 3) and b.local_lanes.shape == (3, 11, 6, 100, 4)
  # The route passes through the EV (origin of each sample) heading along +x.
  for i in range(3):
    r = np.asarray(b.route[i])
    k = np.argmin(np.linalg.norm(r[:, :2], axis=1))
    assert np.linalg.norm(r[k, :2]) < 1.0 and abs(r[k, 2]) < 0.3
  # Edges only between valid lanes.
  e = np.asarray(b.lane_edges)
  v = np.asarray(b.lanes_valid)
  assert not np.any((e > 0) & ~(v[:, :, None] & v[:, None, :]))


def test_window_outside_the_scene_is_refused():
  sc = generate_scene(4)
  with pytest.raises(ValueError, match='leaves no room'):
    make_sample(sc, 5, FeatureConfig())
