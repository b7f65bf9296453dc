"""The directed lane graph: lane centre lines cut into segments of fixed arc length.

Nodes are segments (resampled to P points each); edges are typed
  1 successor   (the end of node i joins the start of node j),
  2 predecessor (the reverse of a successor edge),
  3 left, 4 right (node j lies beside node i on the left / right neighbour lane, same direction),
and stored as a dense [L, L] int matrix for batching (0 = no edge).
"""
import dataclasses

import numpy as np

from jaxplan.data.layouts import resample

NONE, SUCCESSOR, PREDECESSOR, LEFT, RIGHT = range(5)


@dataclasses.dataclass
class LaneGraph:
  """L nodes. points [L, P, 2] world; heading [L, P]; lane_id [L]; index [L] (segment index in
  its lane); s0, s1 [L] arc length range in the lane; speed_limit, lane_type [L];
  edges [L, L] int8 (edges[i, j] = type of the edge from i to j)."""
  points: np.ndarray
  heading: np.ndarray
  lane_id: np.ndarray
  index: np.ndarray
  s0: np.ndarray
  s1: np.ndarray
  speed_limit: np.ndarray
  lane_type: np.ndarray
  edges: np.ndarray

  @property
  def num_nodes(self):
    return len(self.lane_id)


def _interp(poly, cum, s):
  return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], -1)


def build_lane_graph(lanes, segment_length: float, points_per_segment: int) -> LaneGraph:
  """Cuts every lane into ceil(length / segment_length) equal pieces (so no piece is a sliver)."""
  pts, head, lid, idx, s0s, s1s, lim, typ = [], [], [], [], [], [], [], []
  first, last, nodes_of = {}, {}, {}
  for lane in lanes:
    poly = np.asarray(lane.polyline, float)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
    n = max(1, int(np.ceil(cum[-1] / segment_length - 1e-9)))
    edges_s = np.linspace(0.0, cum[-1], n + 1)
    nodes_of[lane.id] = []
    for k in range(n):
      s = np.linspace(edges_s[k], edges_s[k + 1], points_per_segment)
      p = _interp(poly, cum, s)
      d = np.gradient(p, axis=0)
      pts.append(p)
      head.append(np.arctan2(d[:, 1], d[:, 0]))
      nodes_of[lane.id].append(len(lid))
      lid.append(lane.id)
      idx.append(k)
      s0s.append(edges_s[k])
      s1s.append(edges_s[k + 1])
      lim.append(lane.speed_limit)
      typ.append(lane.lane_type)
    first[lane.id], last[lane.id] = nodes_of[lane.id][0], nodes_of[lane.id][-1]
  num = len(lid)
  edges = np.zeros((num, num), np.int8)
  s0s, s1s = np.array(s0s), np.array(s1s)

  def put(i, j, t):
    if edges[i, j] == NONE or t < edges[i, j]:
      edges[i, j] = t

  for lane in lanes:
    ns = nodes_of[lane.id]
    for a, b in zip(ns[:-1], ns[1:]):
      put(a, b, SUCCESSOR)
      put(b, a, PREDECESSOR)
    for succ in lane.successors:
      if succ in first:
        put(last[lane.id], first[succ], SUCCESSOR)
        put(first[succ], last[lane.id], PREDECESSOR)
    for rel, t in (('left', LEFT), ('right', RIGHT)):
      for nb in getattr(lane, rel):
        if nb not in nodes_of:
          continue
        nb_nodes = np.array(nodes_of[nb])
        nb_poly = np.concatenate([pts[j] for j in nb_nodes])
        nb_node_of_pt = np.repeat(nb_nodes, points_per_segment)
        for i in ns:
          mid = pts[i][points_per_segment // 2]
          j = nb_node_of_pt[np.argmin(np.linalg.norm(nb_poly - mid, axis=1))]
          put(i, j, t)
  return LaneGraph(np.array(pts).reshape(num, points_per_segment, 2),
                   np.array(head).reshape(num, points_per_segment), np.array(lid), np.array(idx),
                   s0s, s1s, np.array(lim, float), np.array(typ), edges)
