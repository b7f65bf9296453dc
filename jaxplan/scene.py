"""Scene: one scenario as numpy in world coordinates, the common output of every data source.

A Scene holds agent tracks, the lane map (polylines with ids, speed limits and successor /
predecessor / left / right relations), crosswalk polygons and optional traffic signals.
`Scene(...)` validates strictly and raises `ValueError` naming the field; `Scene.build(...)`
first drops what a loader can legitimately meet (lanes with one point, edges to ids outside the
map) and records the counts in `scene.dropped`.
"""
import dataclasses
from typing import Optional

import numpy as np

# Track channels: tracks[a, s, :]
X, Y, HEADING, VX, VY, LENGTH, WIDTH, HEIGHT, VALID, TYPE = range(10)
TRACK_CHANNELS = ('x', 'y', 'heading', 'vx', 'vy', 'length', 'width', 'height', 'valid', 'type')
# Agent types (WOMD's numbering): 0 unset / other, 1 vehicle, 2 pedestrian, 3 cyclist.
UNSET, VEHICLE, PEDESTRIAN, CYCLIST = 0, 1, 2, 3
# m/s (25 mph): the urban speed limit assumed where a map carries none (AV2 maps; WOMD lanes whose
# speed_limit_mph is 0)
URBAN_SPEED_LIMIT = 25 * 0.44704


def wrap_angle(a):
  """Wraps angles to [-pi, pi)."""
  return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclasses.dataclass(frozen=True)
class Lane:
  """A lane centre line. polyline [P, 2] metres (P >= 2), speed_limit m/s."""
  id: int
  polyline: np.ndarray
  speed_limit: float
  lane_type: int = 1                 # 1 driving lane (WOMD: 1 freeway, 2 surface street, 3 bike)
  successors: tuple = ()
  predecessors: tuple = ()
  left: tuple = ()
  right: tuple = ()

  @property
  def length(self) -> float:
    return float(np.sum(np.linalg.norm(np.diff(self.polyline, axis=0), axis=1)))


@dataclasses.dataclass(frozen=True)
class Boundary:
  """A road line or road edge. polyline [P, 2] (P >= 2); type: WOMD RoadLineType 1..8 for lines,
  8 + RoadEdgeType (9 boundary, 10 median) for edges, 0 unknown."""
  id: int
  polyline: np.ndarray
  type: int = 0


@dataclasses.dataclass(frozen=True)
class StopSign:
  """A stop sign at position [2] controlling the given lane ids."""
  position: np.ndarray
  lanes: tuple = ()


@dataclasses.dataclass(frozen=True)
class Scene:
  """One scenario. A agents, S steps.

  tracks: [A, S, 10] float64 (x, y, heading, vx, vy, length, width, height, valid, type), world
    frame; invalid steps may carry anything finite or NaN and are never read.
  track_ids: [A] int, unique.  sdc_index: the EV's row.  dt: s.  current_index: the step "now".
  lanes: tuple of Lane (ids unique).  crosswalks: tuple of [Q, 2] polygons.
  signals: optional dict lane_id -> [S] int state (WOMD's numbering; 0 unknown).
  boundaries: tuple of Boundary (road lines and edges).  stop_signs: tuple of StopSign.
  dropped: counts of what Scene.build removed, e.g. {'one_point_lanes': 1, 'dangling_ids': 3}.
  """
  tracks: np.ndarray
  track_ids: np.ndarray
  sdc_index: int
  dt: float
  current_index: int
  lanes: tuple = ()
  crosswalks: tuple = ()
  signals: Optional[dict] = None
  boundaries: tuple = ()
  stop_signs: tuple = ()
  scenario_id: str = ''
  dropped: dict = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    tr = np.asarray(self.tracks, np.float64)
    if tr.ndim != 3 or tr.shape[-1] != 10:
      raise ValueError(f'Scene {self.scenario_id!r}: field tracks must be [A, S, 10], got {tr.shape}')
    a, s, _ = tr.shape
    valid = tr[..., VALID] > 0.5
    pose = tr[..., [X, Y, HEADING, VX, VY, LENGTH, WIDTH]]
    bad = valid[..., None] & ~np.isfinite(pose)
    if bad.any():
      ai, si, ci = np.argwhere(bad)[0]
      ch = ('x', 'y', 'heading', 'vx', 'vy', 'length', 'width')[ci]
      raise ValueError(f'Scene {self.scenario_id!r}: field tracks has non-finite {ch} on a valid '
                       f'step (track {ai}, id {np.asarray(self.track_ids)[ai]}, step {si}); '
                       f'{int(bad.any(-1).sum())} bad valid steps in all')
    tr = tr.copy()
    tr[..., HEADING] = np.where(valid, wrap_angle(np.nan_to_num(tr[..., HEADING])), 0.0)
    object.__setattr__(self, 'tracks', tr)
    ids = np.asarray(self.track_ids)
    if ids.shape != (a,):
      raise ValueError(f'Scene {self.scenario_id!r}: field track_ids must be [{a}], got {ids.shape}')
    if len(np.unique(ids)) != a:
      dup = [int(i) for i in np.unique(ids) if np.sum(ids == i) > 1]
      raise ValueError(f'Scene {self.scenario_id!r}: field track_ids has duplicates {dup[:5]}')
    if not 0 <= int(self.sdc_index) < a:
      raise ValueError(f'Scene {self.scenario_id!r}: field sdc_index {self.sdc_index} outside [0, {a})')
    if not 0 <= int(self.current_index) < s:
      raise ValueError(f'Scene {self.scenario_id!r}: field current_index {self.current_index} '
                       f'outside [0, {s})')
    if not self.dt > 0:
      raise ValueError(f'Scene {self.scenario_id!r}: field dt must be > 0, got {self.dt}')
    lane_ids = [l.id for l in self.lanes]
    if len(set(lane_ids)) != len(lane_ids):
      dup = sorted({i for i in lane_ids if lane_ids.count(i) > 1})
      raise ValueError(f'Scene {self.scenario_id!r}: field lanes has duplicate ids {dup[:5]}')
    known = set(lane_ids)
    for lane in self.lanes:
      pl = np.asarray(lane.polyline)
      if pl.ndim != 2 or pl.shape[1] != 2 or pl.shape[0] < 2:
        raise ValueError(f'Scene {self.scenario_id!r}: field lanes: lane {lane.id} polyline must be '
                         f'[P >= 2, 2], got {pl.shape}')
      if not np.all(np.isfinite(pl)):
        raise ValueError(f'Scene {self.scenario_id!r}: field lanes: lane {lane.id} has non-finite '
                         f'points')
      for rel in ('successors', 'predecessors', 'left', 'right'):
        missing = [i for i in getattr(lane, rel) if i not in known]
        if missing:
          raise ValueError(f'Scene {self.scenario_id!r}: field lanes: lane {lane.id} {rel} names '
                           f'unknown ids {missing[:5]} (use Scene.build to drop them)')
    for b in self.boundaries:
      pl = np.asarray(b.polyline)
      if pl.ndim != 2 or pl.shape[1] != 2 or pl.shape[0] < 2 or not np.all(np.isfinite(pl)):
        raise ValueError(f'Scene {self.scenario_id!r}: field boundaries: boundary {b.id} must be a '
                         f'finite [P >= 2, 2] polyline, got {pl.shape}')
    for i, cw in enumerate(self.crosswalks):
      cw = np.asarray(cw)
      if cw.ndim != 2 or cw.shape[1] != 2 or cw.shape[0] < 3 or not np.all(np.isfinite(cw)):
        raise ValueError(f'Scene {self.scenario_id!r}: field crosswalks[{i}] must be a finite '
                         f'[Q >= 3, 2] polygon, got {cw.shape}')

  @classmethod
  def build(cls, *, lanes=(), crosswalks=(), boundaries=(), stop_signs=(), **kwargs) -> 'Scene':
    """Drops 1-point lanes and boundaries, dangling edge ids and degenerate crosswalks, counting
    them."""
    dropped = dict(kwargs.pop('dropped', {}))
    good_b = []
    for b in boundaries:
      pl = np.asarray(b.polyline, np.float64).reshape(-1, 2)
      if pl.shape[0] >= 2 and np.all(np.isfinite(pl)):
        good_b.append(dataclasses.replace(b, polyline=pl))
      else:
        dropped['short_boundaries'] = dropped.get('short_boundaries', 0) + 1
    kwargs['boundaries'] = tuple(good_b)
    kwargs['stop_signs'] = tuple(stop_signs)
    kept = []
    for lane in lanes:
      if np.asarray(lane.polyline).shape[0] < 2:
        dropped['one_point_lanes'] = dropped.get('one_point_lanes', 0) + 1
      else:
        kept.append(lane)
    known = {l.id for l in kept}
    clean = []
    for lane in kept:
      rels = {}
      for rel in ('successors', 'predecessors', 'left', 'right'):
        ids = tuple(int(i) for i in getattr(lane, rel))
        good = tuple(i for i in ids if i in known)
        if len(good) != len(ids):
          dropped['dangling_ids'] = dropped.get('dangling_ids', 0) + len(ids) - len(good)
        rels[rel] = good
      clean.append(dataclasses.replace(lane, polyline=np.asarray(lane.polyline, np.float64), **rels))
    cws = []
    for cw in crosswalks:
      cw = np.asarray(cw, np.float64)
      if cw.ndim == 2 and cw.shape[0] >= 3 and np.all(np.isfinite(cw)):
        cws.append(cw)
      else:
        dropped['bad_crosswalks'] = dropped.get('bad_crosswalks', 0) + 1
    return cls(lanes=tuple(clean), crosswalks=tuple(cws), dropped=dropped, **kwargs)

  @property
  def num_steps(self) -> int:
    return self.tracks.shape[1]

  @property
  def valid(self) -> np.ndarray:
    """[A, S] bool."""
    return self.tracks[..., VALID] > 0.5

  def lane_by_id(self) -> dict:
    return {l.id: l for l in self.lanes}
