"""CONFLICT edges of the lane graph (data.conflict_distance): hand-solved crossing, merge and
diverge cases, and agreement with the synthetic simulator's own conflict zones."""
import numpy as np
import pytest

from jaxplan.data.features import FeatureConfig
from jaxplan.data.lane_graph import CONFLICT, NONE, build_lane_graph
from jaxplan.data.layouts import LAYOUTS
from jaxplan.data.traffic import Network
from jaxplan.scene import Lane


def _line(a, b, n=121):
  return np.linspace(a, b, n)


def _nodes(g, lane_id):
  return np.flatnonzero(g.lane_id == lane_id)


def _conflicts(g):
  return {(int(i), int(j)) for i, j in zip(*np.nonzero(g.edges == CONFLICT))}


def test_crossing_lanes_conflict_where_they_cross_and_nowhere_else():
  # lane 1 east along y = 0 from x = -30 to 30 (6 nodes of 10 m), lane 2 north along x = 0
  # crossing it at the origin; lanes 3 and 4 continue lane 1 (both its successors: they diverge)
  lanes = [Lane(1, _line((-30.0, 0.0), (30.0, 0.0)), 10.0, successors=(3, 4)),
           Lane(2, _line((0.0, -30.0), (0.0, 30.0)), 10.0),
           Lane(3, _line((30.0, 0.0), (60.0, 0.0)), 10.0, predecessors=(1,)),
           Lane(4, _line((30.0, 0.0), (50.0, 20.0)), 10.0, predecessors=(1,))]
  g = build_lane_graph(lanes, 10.0, 10, conflict_distance=3.0)
  one, two = _nodes(g, 1), _nodes(g, 2)
  # the nodes spanning [-10, 0] and [0, 10] m of each lane hold the crossing; the next ones out
  # end 10 m from the other lane
  near = [(int(i), int(j)) for i in one[2:4] for j in two[2:4]]
  assert _conflicts(g) == set(near) | {(j, i) for i, j in near}
  # without the option the graph is the paper's, edge for edge
  g0 = build_lane_graph(lanes, 10.0, 10)
  np.testing.assert_array_equal(g0.edges, np.where(g.edges == CONFLICT, NONE, g.edges))


def test_merging_lanes_conflict_and_successors_do_not():
  # lanes 1 (east) and 5 (north) both end at (30, 0) and continue as lane 3
  lanes = [Lane(1, _line((-30.0, 0.0), (30.0, 0.0)), 10.0, successors=(3,)),
           Lane(5, _line((30.0, -20.0), (30.0, 0.0)), 10.0, successors=(3,)),
           Lane(3, _line((30.0, 0.0), (60.0, 0.0)), 10.0, predecessors=(1, 5))]
  g = build_lane_graph(lanes, 10.0, 10, conflict_distance=3.0)
  last1, five = _nodes(g, 1)[-1], _nodes(g, 5)
  # lane 5's last node reaches (30, 0) where lane 1 ends; its first node ends 10 m below
  assert _conflicts(g) == {(last1, five[-1]), (five[-1], last1)}


@pytest.mark.parametrize('name', ['junction4', 'merge'])
def test_conflict_edges_join_lanes_the_simulator_lets_conflict(name):
  """Every CONFLICT edge of a synthetic layout joins two lanes that jaxplan.data.traffic's
  Network also has a conflict zone for (it yields there), and every such lane pair has one."""
  lay = LAYOUTS[name](np.random.default_rng(3))
  net = Network.create(lay)
  sim = {(a, c[0]) for a, cs in net.conflicts.items() for c in cs}
  g = build_lane_graph(lay.lanes, 10.0, 10, conflict_distance=3.0)
  pairs = {(int(g.lane_id[i]), int(g.lane_id[j])) for i, j in _conflicts(g)}
  assert pairs and pairs <= sim
  # the simulator measures on the raw polylines, the graph on 10 resampled points per 10 m
  # node (spacing <= 1.2 m): a zone only grazed below 3 m may be missed, none of these are
  assert sim == pairs


def test_the_option_is_validated():
  with pytest.raises(ValueError, match='conflict_distance'):
    FeatureConfig.from_config(dict(conflict_distance=-1.0))
  assert FeatureConfig.from_config(dict(conflict_distance=0.0)).conflict_distance == 0.0
