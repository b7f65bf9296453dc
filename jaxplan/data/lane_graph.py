"""The directed lane graph: lane centre lines cut into segments of fixed arc length.

Nodes are segments (resampled to P points each); edges are typed
  1 successor   (the end of node i joins the start of node j),
  2 predecessor (the reverse of a successor edge),
  3 left, 4 right (node j lies beside node i on the left / right neighbour lane, same direction),
  5 conflict (optional, `conflict_distance` > 0: node j's lane crosses or merges into node i's
    within conflict_distance, lanes related by none of the edges above nor by a common
    predecessor; the places where one vehicle may have to yield to another),
and stored as a dense [L, L] int matrix for batching (0 = no edge).
"""
import dataclasses

import numpy as np

from jaxplan.data.layouts import resample

NONE, SUCCESSOR, PREDECESSOR, LEFT, RIGHT, CONFLICT = range(6)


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


def build_lane_graph(lanes, segment_length: float, points_per_segment: int,
                     conflict_distance: float = 0.0) -> LaneGraph:
  """Cuts every lane into ceil(length / segment_length) equal pieces (so no piece is a sliver).

  conflict_distance > 0 adds the CONFLICT edges (both ways) between the nodes of two lanes whose
  resampled points come closer than it (jaxplan/data/traffic.py's conflict zones at node level).
  """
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
  if conflict_distance > 0:
    _put_conflicts(lanes, nodes_of, np.array(pts), conflict_distance, edges)
  return LaneGraph(np.array(pts).reshape(num, points_per_segment, 2),
                   np.array(head).reshape(num, points_per_segment), np.array(lid), np.array(idx),
                   s0s, s1s, np.array(lim, float), np.array(typ), edges)


def lanes_related(la, lb) -> bool:
  """Lanes that flow into each other, lie side by side or leave one lane together: traffic on
  them follows (IDM) or changes lanes, it never yields at a conflict zone. The one test shared by
  the CONFLICT edges here and the simulator's zones (jaxplan/data/traffic.py)."""
  return (lb.id in la.successors or la.id in lb.successors or lb.id in la.left + la.right
          or la.id in lb.left + lb.right or bool(set(la.predecessors) & set(lb.predecessors)))


def _put_conflicts(lanes, nodes_of, pts, distance, edges):
  """CONFLICT edges in place: nodes of unrelated lanes (not one lane, successor, left / right
  neighbour or sharing a predecessor, in either direction) with points closer than distance.
  pts [num, P, 2]; edges [num, num] (only NONE entries are written)."""
  by_id = {l.id: l for l in lanes}
  ids = [l.id for l in lanes if l.id in nodes_of]
  lo = {i: pts[nodes_of[i]].reshape(-1, 2).min(0) - distance for i in ids}
  hi = {i: pts[nodes_of[i]].reshape(-1, 2).max(0) + distance for i in ids}
  for ia, a in enumerate(ids):
    for b in ids[ia + 1:]:
      if np.any(hi[a] < lo[b]) or np.any(hi[b] < lo[a]) or lanes_related(by_id[a], by_id[b]):
        continue
      na, nb = np.array(nodes_of[a]), np.array(nodes_of[b])
      d = np.linalg.norm(pts[na][:, None, :, None] - pts[nb][None, :, None, :], axis=-1)
      close = d.min(axis=(2, 3)) < distance                         # [len(na), len(nb)]
      for i, j in zip(*np.nonzero(close)):
        for u, v in ((na[i], nb[j]), (nb[j], na[i])):
          if edges[u, v] == NONE:
            edges[u, v] = CONFLICT
