"""Scene + current step -> one Sample (a `Batch` without the leading axis), in the EV frame.

`make_samples(scene, cfg)` windows a scenario (stride `window_stride`) and returns the samples;
`make_sample(scene, t, cfg, prepared)` builds one. Everything is numpy: this is preprocessing.
"""
import dataclasses

import numpy as np

from jaxplan.batch import Batch
from jaxplan.data.lane_graph import build_lane_graph
from jaxplan.data.layouts import resample
from jaxplan.data.route import crop_route, route_polyline
from jaxplan.scene import (HEADING, LENGTH, TYPE, URBAN_SPEED_LIMIT, VEHICLE, VX, VY, WIDTH, X, Y,
                           wrap_angle)


OPTIONAL_ZERO = ('conflict_distance',)   # FeatureConfig fields where 0 switches a feature off


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
  """Sizes of a Sample (see configs/default.py: data)."""
  num_agents: int = 10
  history: int = 20
  future: int = 50
  window_stride: int = 10
  lane_radius: float = 60.0
  segment_length: float = 10.0
  points_per_segment: int = 10
  max_lanes: int = 64
  crosswalk_radius: float = 50.0
  max_crosswalks: int = 4
  crosswalk_points: int = 16
  route_points: int = 200
  route_spacing: float = 1.0
  route_behind: float = 30.0
  local_lanes: int = 6
  local_points: int = 100
  local_length: float = 50.0
  speed_lookahead: float = 100.0          # m of route ahead whose lanes set the speed limit
  default_speed_limit: float = URBAN_SPEED_LIMIT   # m/s where no lane on the route has one
  conflict_distance: float = 0.0          # m; > 0: CONFLICT lane edges (jaxplan/data/lane_graph.py)

  @classmethod
  def from_config(cls, data_cfg) -> 'FeatureConfig':
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: data_cfg[k] for k in data_cfg.keys() if k in names}
    out = cls(**values)
    for k in names:
      v = getattr(out, k)
      if k in OPTIONAL_ZERO:
        if not v >= 0:
          raise ValueError(f'data config: {k} must be >= 0 (0: off), got {v}')
      elif not v > 0:
        raise ValueError(f'data config: {k} must be > 0, got {v}')
    return out


class Frame:
  """The EV frame at one step: world -> local (x forward, y left) and back."""

  def __init__(self, x, y, heading):
    self.origin = np.array([x, y], float)
    self.heading = float(heading)
    c, s = np.cos(heading), np.sin(heading)
    self.rot = np.array([[c, s], [-s, c]])          # world -> local

  def points(self, xy):
    return (np.asarray(xy) - self.origin) @ self.rot.T

  def vectors(self, v):
    return np.asarray(v) @ self.rot.T

  def angles(self, a):
    return wrap_angle(np.asarray(a) - self.heading)

  def to_world(self, xy):
    return np.asarray(xy) @ self.rot + self.origin


@dataclasses.dataclass
class Prepared:
  """Per-scene work shared by all its windows."""
  graph: object
  route_line: np.ndarray      # [K, 2] world
  lane_cum: dict


def prepare(scene, cfg: FeatureConfig) -> Prepared:
  graph = build_lane_graph(scene.lanes, cfg.segment_length, cfg.points_per_segment,
                           cfg.conflict_distance)
  cum = {l.id: np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(l.polyline, axis=0), axis=1))]
         for l in scene.lanes}
  return Prepared(graph, route_polyline(scene, ahead=cfg.route_spacing * cfg.route_points,
                                        behind=cfg.route_behind), cum)


def window_indices(scene, cfg: FeatureConfig):
  """Current steps of the windows: H - 1, H - 1 + stride, ... with T future steps left."""
  last = scene.num_steps - 1 - cfg.future
  return list(range(cfg.history - 1, last + 1, cfg.window_stride))


def select_agents(scene, t, num_agents):
  """Indices of the num_agents tracks nearest the EV among those valid at t (EV excluded)."""
  valid = scene.valid[:, t].copy()
  valid[scene.sdc_index] = False
  cand = np.where(valid)[0]
  ev = scene.tracks[scene.sdc_index, t, [X, Y]]
  d = np.linalg.norm(scene.tracks[cand, t][:, [X, Y]] - ev, axis=1)
  return cand[np.argsort(d, kind='stable')][:num_agents]


def _states(frame, rows):
  """rows [..., 10] world -> [..., 5] local (x, y, heading, vx, vy)."""
  out = np.zeros(rows.shape[:-1] + (5,))
  out[..., :2] = frame.points(rows[..., [X, Y]])
  out[..., 2] = frame.angles(rows[..., HEADING])
  out[..., 3:] = frame.vectors(rows[..., [VX, VY]])
  return out


def _local_lanes(scene, prep, frame, positions, headings, valid, cfg):
  """DIPP-style per-agent local map: up to 6 lanes nearest each agent (heading within 90 deg
  for vehicles), from the agent's projection forward local_length m, at local_points points."""
  a = len(positions)
  out = np.zeros((a, cfg.local_lanes, cfg.local_points, 4))
  ok = np.zeros((a, cfg.local_lanes), bool)
  lanes = scene.lanes
  for i in range(a):
    if not valid[i]:
      continue
    scored = []
    for lane in lanes:
      d = np.linalg.norm(lane.polyline - positions[i], axis=1)
      k = int(np.argmin(d))
      if d[k] > 10.0:
        continue
      seg = lane.polyline[min(k + 1, len(lane.polyline) - 1)] - lane.polyline[max(k - 1, 0)]
      dh = abs(float(wrap_angle(np.arctan2(seg[1], seg[0]) - headings[i])))
      if dh < np.pi / 2:
        scored.append((d[k] + 2.0 * dh, lane, k))
    scored.sort(key=lambda x: x[0])
    for j, (_, lane, k) in enumerate(scored[:cfg.local_lanes]):
      cum = prep.lane_cum[lane.id]
      s = cum[k] + np.linspace(0, cfg.local_length, cfg.local_points)
      pts = np.stack([np.interp(s, cum, lane.polyline[:, 0]),
                      np.interp(s, cum, lane.polyline[:, 1])], -1)
      d = np.gradient(pts, axis=0)
      out[i, j, :, :2] = frame.points(pts)
      out[i, j, :, 2] = frame.angles(np.arctan2(d[:, 1], d[:, 0]))
      out[i, j, :, 3] = lane.speed_limit
      ok[i, j] = True
  return out, ok


def make_sample(scene, t, cfg: FeatureConfig, prep: Prepared = None, local_map: bool = True,
                partial_future: bool = False):
  """The Sample for current step t (numpy Batch without the leading axis).

  partial_future: allow t closer than T steps to the end of the log (the missing future steps
  are marked invalid): closed-loop simulation re-observes at every step up to the log's end.
  """
  prep = prep or prepare(scene, cfg)
  last = scene.num_steps - 1 if partial_future else scene.num_steps - 1 - cfg.future
  if not cfg.history - 1 <= t <= last:
    raise ValueError(f'Scene {scene.scenario_id!r}: step {t} leaves no room for H={cfg.history} '
                     f'past and T={cfg.future} future steps in {scene.num_steps}')
  tr, valid = scene.tracks, scene.valid
  ev_row = tr[scene.sdc_index, t]
  if not valid[scene.sdc_index, t]:
    raise ValueError(f'Scene {scene.scenario_id!r}: the EV (track {scene.sdc_index}) is not valid '
                     f'at step {t}')
  frame = Frame(ev_row[X], ev_row[Y], ev_row[HEADING])
  rows = np.r_[scene.sdc_index, select_agents(scene, t, cfg.num_agents)]
  a = cfg.num_agents + 1
  hist_steps = np.arange(t - cfg.history + 1, t + 1)
  fut_all = np.arange(t + 1, t + cfg.future + 1)
  fut_in = fut_all < scene.num_steps
  fut_steps = np.minimum(fut_all, scene.num_steps - 1)
  agents = np.zeros((a, cfg.history, 5))
  agents_valid = np.zeros((a, cfg.history), bool)
  future = np.zeros((a, cfg.future, 5))
  future_valid = np.zeros((a, cfg.future), bool)
  agents_type = np.zeros((a,), np.int32)
  agents_size = np.zeros((a, 2))
  for slot, r in enumerate(rows):
    hv = valid[r, hist_steps]
    fv = valid[r, fut_steps] & fut_in
    agents[slot] = np.where(hv[:, None], _states(frame, np.nan_to_num(tr[r, hist_steps])), 0.0)
    future[slot] = np.where(fv[:, None], _states(frame, np.nan_to_num(tr[r, fut_steps])), 0.0)
    agents_valid[slot], future_valid[slot] = hv, fv
    agents_type[slot] = VEHICLE if r == scene.sdc_index else int(tr[r, t, TYPE])
    agents_size[slot] = tr[r, t, [LENGTH, WIDTH]]

  # lane graph nodes near the EV, nearest first
  g = prep.graph
  lanes = np.zeros((cfg.max_lanes, cfg.points_per_segment, 5))
  lanes_valid = np.zeros((cfg.max_lanes,), bool)
  edges = np.zeros((cfg.max_lanes, cfg.max_lanes), np.int32)
  if g.num_nodes:
    dist = np.min(np.linalg.norm(g.points - frame.origin, axis=-1), axis=-1)
    near = np.where(dist <= cfg.lane_radius)[0]
    near = near[np.argsort(dist[near], kind='stable')][:cfg.max_lanes]
    n = len(near)
    lanes[:n, :, :2] = frame.points(g.points[near])
    lanes[:n, :, 2] = frame.angles(g.heading[near])
    lanes[:n, :, 3] = g.speed_limit[near, None]
    lanes[:n, :, 4] = g.lane_type[near, None]
    lanes_valid[:n] = True
    edges[:n, :n] = g.edges[np.ix_(near, near)]

  crosswalks = np.zeros((cfg.max_crosswalks, cfg.crosswalk_points, 2))
  crosswalks_valid = np.zeros((cfg.max_crosswalks,), bool)
  if scene.crosswalks:
    cdist = np.array([np.min(np.linalg.norm(cw - frame.origin, axis=1)) for cw in scene.crosswalks])
    order = [i for i in np.argsort(cdist, kind='stable') if cdist[i] <= cfg.crosswalk_radius]
    for j, i in enumerate(order[:cfg.max_crosswalks]):
      ring = np.r_[scene.crosswalks[i], scene.crosswalks[i][:1]]
      ring = resample(ring, 0.1)
      pick = np.linspace(0, len(ring) - 1, cfg.crosswalk_points, endpoint=False).astype(int)
      crosswalks[j] = frame.points(ring[pick])
      crosswalks_valid[j] = True

  route_w = crop_route(prep.route_line, frame.origin, cfg.route_points, cfg.route_spacing,
                       cfg.route_behind)
  route = np.c_[frame.points(route_w[:, :2]), frame.angles(route_w[:, 2])]
  speed_limit = _speed_limit(prep.graph, route_w, cfg)

  if local_map:
    pos = tr[rows, t][:, [X, Y]]
    loc, loc_ok = _local_lanes(scene, prep, frame, pos, tr[rows, t, HEADING],
                               np.ones(len(rows), bool), cfg)
    local = np.zeros((a, cfg.local_lanes, cfg.local_points, 4))
    local_ok = np.zeros((a, cfg.local_lanes), bool)
    local[:len(rows)], local_ok[:len(rows)] = loc, loc_ok
  else:
    local = np.zeros((a, cfg.local_lanes, cfg.local_points, 4))
    local_ok = np.zeros((a, cfg.local_lanes), bool)
  return Batch(agents=agents, agents_valid=agents_valid, agents_type=agents_type,
               agents_size=agents_size, future=future, future_valid=future_valid, lanes=lanes,
               lanes_valid=lanes_valid, lane_edges=edges, crosswalks=crosswalks,
               crosswalks_valid=crosswalks_valid, route=route, speed_limit=np.float64(speed_limit),
               local_lanes=local, local_lanes_valid=local_ok)


def _speed_limit(graph, route_w, cfg: FeatureConfig, match_dist=2.0, match_heading=np.pi / 4):
  """The EV's speed limit: the maximum over the lanes of the route ahead (DIPP: the maximum over
  its reference line), m/s.

  Lane-graph nodes within `match_dist` of a route point from the EV to `speed_lookahead` metres
  ahead, heading within `match_heading` of the route's, are the route's lanes. A limit of 0 means
  "unknown" (WOMD lanes with speed_limit_mph = 0; stopping the EV on them would be wrong), so
  only positive limits count; with none, `default_speed_limit` (25 mph, as for AV2 maps, which
  carry no limits).

  route_w: [R, 3] world route (x, y, heading) starting `route_behind` metres behind the EV.
  """
  if graph.num_nodes:
    first = int(round(cfg.route_behind / cfg.route_spacing))
    last = first + int(round(cfg.speed_lookahead / cfg.route_spacing)) + 1
    ahead = route_w[first:last]
    d = np.linalg.norm(graph.points[None] - ahead[:, None, None, :2], axis=-1)   # [Q, L, P]
    dh = np.abs(wrap_angle(graph.heading[None] - ahead[:, None, None, 2]))
    on_route = np.any((d < match_dist) & (dh < match_heading), axis=(0, 2))       # [L]
    limits = graph.speed_limit[on_route]
    limits = limits[limits > 0]
    if limits.size:
      return float(limits.max())
  return float(cfg.default_speed_limit)


def make_samples(scene, cfg: FeatureConfig, local_map: bool = True):
  """All windows of a scene: list of Samples."""
  prep = prepare(scene, cfg)
  return [make_sample(scene, t, cfg, prep, local_map) for t in window_indices(scene, cfg)]
