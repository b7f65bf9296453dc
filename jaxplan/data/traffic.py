"""A small rule-based traffic simulator for the synthetic source (numpy).

Vehicles drive along lane routes with the Intelligent Driver Model; at every junction the next
lane is drawn at random when the vehicle gets close (so the same past has several futures).
Conflicting lanes (crossing or merging connectors) are resolved by sequential commitment with a
random gap acceptance per vehicle: a vehicle yields at the conflict point while another vehicle
has committed to it, or would reach it sooner than its accepted gap; once close enough with no
active conflict it commits. Vehicles stop for pedestrians on crosswalks ahead; pedestrians start
crossing at random times when no vehicle is about to reach the crosswalk. Some vehicles change
lanes when the adjacent lane is free. The EV is a vehicle with cautious settings.

Random draws made up to the scene's current step come from `rng_past`, later ones from
`rng_future`: re-running with another future seed keeps the past identical and re-draws the
future. A junction choice is drawn EXTEND_AT metres before the lane ends, so at the switch a
vehicle may already hold a choice it has not acted on (the past shows at most weak traces of it:
the turn's lower desired speed, yielding at its conflicts). `redraw_routes=True` forgets those
choices at the switch, so they are drawn again from `rng_future` like every later decision;
`driver_prior` also draws every other vehicle's hidden driver parameters again there.
"""
import bisect
import dataclasses

import numpy as np

from jaxplan.data.lane_graph import lanes_related
from jaxplan.scene import PEDESTRIAN, VEHICLE

LOOKAHEAD = 50.0      # m of path scanned for leaders
EXTEND_AT = 20.0      # m of remaining path below which the next lane is drawn (late: multimodal)
IDM_DELTA = 4.0
ZONE_DIST = 3.0       # m: lanes closer than this form a conflict zone
MAX_DECEL = 7.5       # m/s^2, hard bound


@dataclasses.dataclass
class Network:
  """Lanes indexed by id with arc-length tables and precomputed lane-pair conflicts."""
  lanes: dict           # id -> Lane
  cum: dict             # id -> [P] arc length at each point
  conflicts: dict       # id -> list of (other_id, enter, exit, other_enter, other_exit) (m)
  crossings: dict       # id -> list of (crosswalk index, s_enter)

  @classmethod
  def create(cls, layout):
    lanes = {l.id: l for l in layout.lanes}
    cum = {i: np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(l.polyline, axis=0), axis=1))]
           for i, l in lanes.items()}
    conflicts = {i: [] for i in lanes}
    ids = sorted(lanes)
    boxes = {i: (l.polyline.min(0) - ZONE_DIST, l.polyline.max(0) + ZONE_DIST)
             for i, l in lanes.items()}
    for ia, a in enumerate(ids):
      for b in ids[ia + 1:]:
        la, lb = lanes[a], lanes[b]
        if lanes_related(la, lb):
          continue
        (lo_a, hi_a), (lo_b, hi_b) = boxes[a], boxes[b]
        if np.any(hi_a < lo_b) or np.any(hi_b < lo_a):
          continue
        zone = _conflict_zone(la.polyline, cum[a], lb.polyline, cum[b])
        if zone is not None:
          (a0, a1), (b0, b1) = zone
          conflicts[a].append((b, a0, a1, b0, b1))
          conflicts[b].append((a, b0, b1, a0, a1))
    crossings = {i: [] for i in lanes}
    for c, poly in enumerate(layout.crosswalks):
      for i, l in lanes.items():
        inside = _in_convex(l.polyline, poly)
        if inside.any():
          crossings[i].append((c, float(cum[i][np.argmax(inside)])))
    return cls(lanes, cum, conflicts, crossings)


def _conflict_zone(p, cum_p, q, cum_q):
  """Arc-length intervals of p and q where they are within ZONE_DIST of each other, or None."""
  d = _dist(p[::2], q[::2])                                         # 1 m resolution
  near_p, near_q = d.min(1) < ZONE_DIST, d.min(0) < ZONE_DIST
  if not near_p.any():
    return None
  ip, iq = np.where(near_p)[0], np.where(near_q)[0]
  sp, sq = cum_p[::2], cum_q[::2]
  return (float(sp[ip[0]]), float(sp[ip[-1]])), (float(sq[iq[0]]), float(sq[iq[-1]]))


def _dist(a, b):
  """Distances [N, K] between points a [N, 2] and b [K, 2]: np.linalg.norm's float operations
  (the same bits) without its overhead."""
  dx, dy = a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]
  return np.sqrt(dx * dx + dy * dy)


def _in_convex(points, poly):
  """Points [P, 2] inside a convex polygon [Q, 2] (either orientation)."""
  e = np.roll(poly, -1, 0) - poly
  rel = points[:, None, :] - poly[None]
  cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
  return np.all(cross >= 0, 1) | np.all(cross <= 0, 1)


@dataclasses.dataclass
class Vehicle:
  path: list             # lane ids
  offsets: list          # path arc length at the start of each lane, then the path's end
  s: float
  v: float
  length: float
  width: float
  v_factor: float        # desired speed / limit
  headway: float         # IDM T (s)
  a_max: float
  b_comf: float
  gap_accept: float      # s, accepted time gap at conflicts
  is_ev: bool = False
  lat: float = 0.0       # lateral offset during a lane change (m, left positive)
  lc_target: int = 0     # lane id being changed to (0: none)
  lc_t: float = 0.0
  lc_sign: float = 0.0
  lc_duration: float = 4.0   # s a lane change takes
  committed: set = dataclasses.field(default_factory=set)
  accept: dict = dataclasses.field(default_factory=dict)   # zone -> accepted gap (s)
  ended: bool = False    # path ran off the map
  cache: tuple = None    # (path key, xy [P, 2], arc length [P], both as lists) of the path


@dataclasses.dataclass
class Pedestrian:
  start: np.ndarray      # [2]
  end: np.ndarray        # [2]
  crosswalk: int
  speed: float
  hazard: float          # probability per step of starting once the gap is free
  gap_accept: float
  s: float = 0.0
  v: float = 0.0
  state: int = 0         # 0 waiting, 1 crossing, 2 done

  @property
  def length(self):
    return float(np.linalg.norm(self.end - self.start))


class Simulator:
  """Steps vehicles and pedestrians; `run` returns tracks [A, S, 10]."""

  def __init__(self, net: Network, vehicles, pedestrians, dt, rng_past, rng_future,
               switch_step, redraw_routes: bool = False, driver_prior: dict = None,
               hidden=()):
    self.net, self.veh, self.ped, self.dt = net, vehicles, pedestrians, dt
    # hidden: record rows (vehicles, then pedestrians) taken out of the simulation at the switch:
    # after it nobody sees them and they are recorded as invalid where they stood (a diagnostic
    # of what agents a predictor does not observe contribute to the others' futures)
    self.all_veh, self.all_ped = list(vehicles), list(pedestrians)
    self.hidden = frozenset(int(h) for h in hidden)
    if self.hidden and not all(0 <= h < len(vehicles) + len(pedestrians) for h in self.hidden):
      raise ValueError(f'traffic: hidden rows must be in [0, {len(vehicles) + len(pedestrians)}), '
                       f'got {sorted(self.hidden)}')
    if any(vehicles[h].is_ev for h in self.hidden if h < len(vehicles)):
      raise ValueError('traffic: the EV cannot be hidden')
    self.rng_past, self.rng_future, self.switch_step = rng_past, rng_future, switch_step
    self.redraw_routes = redraw_routes
    self.driver_prior = driver_prior     # name -> (low, high): re-drawn at the switch (or None)
    self.step_index = 0
    self._sizes = np.array([(v.length, v.width) for v in vehicles]).reshape(-1, 2)   # [V, 2]

  @property
  def rng(self):
    return self.rng_past if self.step_index <= self.switch_step else self.rng_future

  # --- geometry -------------------------------------------------------------------------
  def lane_at(self, veh, s):
    k = bisect.bisect_right(veh.offsets, s) - 1      # offsets: a sorted list
    return min(max(k, 0), len(veh.path) - 1)

  def _polyline(self, veh):
    """The vehicle's whole drawn path as one polyline (cached until the path changes)."""
    key = (tuple(veh.path), veh.offsets[0])
    if veh.cache is None or veh.cache[0] != key:
      xy = [self.net.lanes[veh.path[0]].polyline]
      cum = [self.net.cum[veh.path[0]] + veh.offsets[0]]
      for lid, off in zip(veh.path[1:], veh.offsets[1:]):
        xy.append(self.net.lanes[lid].polyline[1:])
        cum.append(self.net.cum[lid][1:] + off)
      xy, cum = np.concatenate(xy), np.concatenate(cum)
      keep = np.r_[True, np.diff(cum) > 1e-6]
      xy, cum = xy[keep], cum[keep]
      veh.cache = (key, xy, cum, cum.tolist(), xy.tolist())    # lists: `pose`'s scalar path
    return veh.cache[1], veh.cache[2]

  def poses_at(self, veh, s):
    """(x, y, heading) [K, 3] on the path at arc lengths s [K]; straight past the ends."""
    xy, cum = self._polyline(veh)
    s = np.atleast_1d(np.asarray(s, float))
    last = len(cum) - 2
    j = np.minimum(np.maximum(np.searchsorted(cum, s, side='right') - 1, 0), last)
    seg = xy[j + 1] - xy[j]
    t = (s - cum[j]) / np.maximum(cum[j + 1] - cum[j], 1e-9)
    # inside the path t is in [0, 1]; before the start / past the end it extrapolates
    t = np.where(j == last, np.maximum(t, 0.0), np.minimum(np.maximum(t, 0.0), 1.0))
    t = np.where((j == 0) & (s < cum[0]), (s - cum[0]) / np.maximum(cum[1] - cum[0], 1e-9), t)
    out = np.empty((len(s), 3))
    out[:, :2] = xy[j] + t[:, None] * seg
    out[:, 2] = np.arctan2(seg[:, 1], seg[:, 0])
    return out

  def pose(self, veh, s):
    """(x, y, heading) at one arc length s: `poses_at` for a scalar, with the same float
    operations in the same order (the same bits), without numpy's per-call overhead."""
    xy, cum = self._polyline(veh)
    cl = veh.cache[3]
    last = len(cl) - 2
    j = min(max(bisect.bisect_right(cl, s) - 1, 0), last)
    c0, c1 = cl[j], cl[j + 1]
    x0, y0 = veh.cache[4][j]
    dx, dy = veh.cache[4][j + 1][0] - x0, veh.cache[4][j + 1][1] - y0
    t = (s - c0) / max(c1 - c0, 1e-9)
    t = max(t, 0.0) if j == last else min(max(t, 0.0), 1.0)
    if j == 0 and s < cl[0]:
      t = (s - cl[0]) / max(cl[1] - cl[0], 1e-9)
    return x0 + t * dx, y0 + t * dy, float(np.arctan2(dy, dx))

  def position(self, veh):
    """(x, y, heading) including the lateral offset of a lane change in progress."""
    x, y, h = self.pose(veh, veh.s)
    if veh.lat:
      x, y = x - veh.lat * np.sin(h), y + veh.lat * np.cos(h)
    return x, y, h

  # --- decisions --------------------------------------------------------------------------
  def step(self):
    dt = self.dt
    if self.step_index == self.switch_step + 1:
      if self.redraw_routes or self.driver_prior:
        self._forget_unentered_lanes()
      if self.driver_prior:
        self._redraw_drivers()
      if self.hidden:
        self._hide()
    for veh in self.veh:
      self._extend_drawn(veh)
    poses = np.array([self.position(v) for v in self.veh]).reshape(-1, 3)
    ped_xy = np.array([p.start + min(p.s, p.length) * (p.end - p.start) / p.length
                       for p in self.ped]).reshape(-1, 2)
    acc = np.zeros(len(self.veh))
    for i, veh in enumerate(self.veh):
      acc[i] = self._accel(i, veh, poses, ped_xy)
    for i, veh in enumerate(self.veh):
      veh.v = max(veh.v + acc[i] * dt, 0.0)
      veh.s += veh.v * dt
      self._lane_change(veh, poses)
    for p in self.ped:
      self._ped_step(p, poses)
    self.step_index += 1

  def _forget_unentered_lanes(self):
    """Drops every drawn lane a vehicle has not entered yet (the EV's route, and a lane change
    in progress, are kept): the next `_extend_drawn` draws them again."""
    for veh in self.veh:
      if veh.is_ev or veh.lc_target:
        continue
      k = self.lane_at(veh, veh.s)
      if k + 1 < len(veh.path):
        del veh.path[k + 1:]
        del veh.offsets[k + 2:]
        veh.ended = False

  def _hide(self):
    """Takes the hidden rows out of the simulation (the vehicles' sizes table follows)."""
    nv = len(self.all_veh)
    self.veh = [v for k, v in enumerate(self.all_veh) if k not in self.hidden]
    self.ped = [p for k, p in enumerate(self.all_ped) if nv + k not in self.hidden]
    self._sizes = np.array([(v.length, v.width) for v in self.veh]).reshape(-1, 2)

  def _redraw_drivers(self):
    """Every other vehicle's driver parameters drawn again from `driver_prior` (uniform), and
    the gaps it accepted at conflict zones it has not committed to forgotten (drawn again at the
    next encounter)."""
    for veh in self.veh:
      if veh.is_ev:
        continue
      for name in sorted(self.driver_prior):
        lo, hi = self.driver_prior[name]
        setattr(veh, name, float(self.rng_future.uniform(lo, hi)))
      veh.accept = {k: g for k, g in veh.accept.items() if k in veh.committed}

  def _extend_drawn(self, veh):
    # offsets has len(path) + 1 entries: the start of each lane and the end of the last one.
    while not veh.ended and veh.offsets[-1] - veh.s < EXTEND_AT:
      lane = self.net.lanes[veh.path[-1]]
      if not lane.successors:
        veh.ended = True
        break
      nxt = lane.successors[int(self.rng.integers(len(lane.successors)))]
      veh.path.append(nxt)
      veh.offsets.append(veh.offsets[-1] + self.net.cum[nxt][-1])

  def _obstacles(self, i, veh, poses, ped_xy):
    """(gap, speed of obstacle) candidates ahead on the path."""
    out = []
    ahead = self.poses_at(veh, veh.s + np.arange(int(LOOKAHEAD) + 1.0))   # [K, 3], 1 m apart
    pts, heading_ahead = ahead[:, :2], ahead[:, 2]
    others = [j for j in range(len(self.veh)) if j != i]
    if others:
      xy = poses[others, :2]
      d = _dist(xy, pts)                                                  # [O, K]
      k = np.argmin(d, 1)
      dmin = d[np.arange(len(others)), k]
      rel = poses[others, 2] - heading_ahead[k]
      length, width = self._sizes[others, 0], self._sizes[others, 1]
      # the others' half extents across my path, from their headings relative to the path
      across = 0.5 * (np.abs(length * np.sin(rel)) + np.abs(width * np.cos(rel)))
      near = (dmin < across + 0.5 * veh.width + 0.4) & (k > 0)
      for o in np.flatnonzero(near):
        other = self.veh[others[o]]
        out.append((k[o] - 0.5 * (veh.length + other.length),
                    other.v * max(np.cos(rel[o]), 0.0)))
    if len(ped_xy):
      d = _dist(ped_xy, pts)
      k = np.argmin(d, 1)
      for q, p in enumerate(self.ped):
        if p.state == 1 and d[q, k[q]] < 0.5 * veh.width + 1.5 and k[q] > 0:
          out.append((k[q] - 0.5 * veh.length - 1.0, 0.0))
    return out

  def _conflict_stops(self, i, veh):
    """Virtual stops (gaps) before conflict zones held by others and occupied crosswalks.

    A zone is held by vehicle j if j committed to it or is inside it; vehicle i also yields if j
    would reach it within i's accepted gap. Otherwise i commits once its stopping distance plus
    a margin reaches the zone (and a vehicle already inside a zone is committed to it).
    """
    stops = []
    front = veh.s + 0.5 * veh.length
    for lid, off in zip(veh.path, veh.offsets):
      if off > veh.s + LOOKAHEAD:
        break
      for other_lane, enter, exit_, o_enter, o_exit in self.net.conflicts[lid]:
        a0, a1 = off + enter, off + exit_
        if veh.s - 0.5 * veh.length > a1:          # passed the zone
          continue
        key = (lid, other_lane)
        if front > a0:                             # inside: cannot stop any more
          veh.committed.add(key)
        if key in veh.committed:
          continue
        for j, other in enumerate(self.veh):
          if j == i or other_lane not in other.path:
            continue
          k = other.path.index(other_lane)
          b0, b1 = other.offsets[k] + o_enter, other.offsets[k] + o_exit
          o_front, o_rear = other.s + 0.5 * other.length, other.s - 0.5 * other.length
          if o_rear > b1 or o_front < b0 - LOOKAHEAD:
            continue
          ttc = (b0 - o_front) / max(other.v, 0.5)
          if key not in veh.accept:               # drawn at the first encounter of this zone
            veh.accept[key] = veh.gap_accept * float(self.rng.uniform(0.5, 1.5))
          if (other_lane, lid) in other.committed or o_front > b0 or ttc < veh.accept[key]:
            stops.append(a0 - front - 1.0)
            break
        else:
          if a0 - front < veh.v ** 2 / (2 * veh.b_comf) + 6.0:
            veh.committed.add(key)
      for cw, s_enter in self.net.crossings[lid]:
        c_i = off + s_enter
        if c_i - front < 0.0:                      # already on it: keep going
          continue
        if any(p.crosswalk == cw and p.state == 1 for p in self.ped):
          stops.append(c_i - front - 1.0)
    return stops

  def _desired_speed(self, veh):
    """IDM desired speed: the lane's limit, lowered ahead of slower lanes. Before the next lane
    is drawn, the slowest possible successor counts (drivers slow down at junctions whatever
    their turn)."""
    lid = veh.path[self.lane_at(veh, veh.s)]
    v0 = veh.v_factor * self.net.lanes[lid].speed_limit
    ahead = list(zip(veh.path[1:], veh.offsets[1:-1]))
    last = self.net.lanes[veh.path[-1]]
    if last.successors:
      slowest = min(last.successors, key=lambda n: self.net.lanes[n].speed_limit)
      ahead.append((slowest, veh.offsets[-1]))
    for nid, off in ahead:
      dist = off - veh.s
      if 0 < dist < 80.0:
        lim = veh.v_factor * self.net.lanes[nid].speed_limit
        v0 = min(v0, np.sqrt(lim ** 2 + 2.0 * veh.b_comf * 0.6 * dist))
    return max(v0, 1.0)

  def _accel(self, i, veh, poses, ped_xy):
    v0 = self._desired_speed(veh)
    free = veh.a_max * (1.0 - (veh.v / v0) ** IDM_DELTA)
    cands = self._obstacles(i, veh, poses, ped_xy)
    cands += [(g, 0.0) for g in self._conflict_stops(i, veh)]
    acc = free
    for gap, v_lead in cands:
      gap = max(gap, 0.1)
      s_star = 2.0 + veh.v * veh.headway + veh.v * (veh.v - v_lead) / (2 * np.sqrt(veh.a_max * veh.b_comf))
      acc = min(acc, veh.a_max * (1.0 - (veh.v / v0) ** IDM_DELTA - (max(s_star, 0.0) / gap) ** 2))
    return float(np.clip(acc, -MAX_DECEL, veh.a_max))

  def _lane_change(self, veh, poses):
    dt = self.dt
    if veh.lc_target:
      veh.lc_t += dt
      veh.lat = veh.lc_sign * 3.5 * 0.5 * (1 - np.cos(np.pi * min(veh.lc_t / veh.lc_duration,
                                                                  1.0)))
      if veh.lc_t >= veh.lc_duration:
        k = self.lane_at(veh, veh.s)
        local = veh.s - veh.offsets[k]
        veh.path = [veh.lc_target]
        veh.offsets = [veh.s - local, veh.s - local + self.net.cum[veh.lc_target][-1]]
        veh.lc_target, veh.lat, veh.lc_t = 0, 0.0, 0.0
      return
    if veh.is_ev:
      return
    lid = veh.path[self.lane_at(veh, veh.s)]
    lane = self.net.lanes[lid]
    options = [(n, 1.0) for n in lane.left] + [(n, -1.0) for n in lane.right]
    if not options or self.rng.random() > 0.01:
      return
    target, sign = options[int(self.rng.integers(len(options)))]
    local = veh.s - veh.offsets[self.lane_at(veh, veh.s)]
    if local + 4.0 * veh.v + 10 > self.net.cum[target][-1] or self.net.conflicts[target]:
      return
    tpoly = self.net.lanes[target].polyline
    for other in self.veh:
      if other is veh:
        continue
      p_other = np.array(self.position(other)[:2])
      d = np.linalg.norm(tpoly - p_other, axis=1)
      if d.min() < 2.5:
        p_self = np.array(self.position(veh)[:2])
        gap = np.linalg.norm(p_other - p_self)
        if gap < 20.0 + 2.0 * abs(veh.v - other.v) * 2:
          return
    veh.lc_target, veh.lc_sign, veh.lc_t = target, sign, 0.0

  def _ped_step(self, p, poses):
    if p.state == 0:
      if self.rng.random() < p.hazard and self._crosswalk_free(p, poses):
        p.state = 1
    elif p.state == 1:
      remaining = max(p.length - p.s, 0.0)
      p.v = min(p.v + 1.5 * self.dt, p.speed, np.sqrt(2 * 1.5 * remaining))   # ramp up and down
      p.s += p.v * self.dt
      if remaining < 0.05:
        p.state, p.v = 2, 0.0

  def _crosswalk_free(self, p, poses):
    for veh in self.veh:
      for lid, off in zip(veh.path, veh.offsets):
        for cw, s_enter in self.net.crossings[lid]:
          if cw != p.crosswalk:
            continue
          dist = off + s_enter - veh.s
          if -veh.length - 6.0 < dist < 60.0 and (dist <= 6.0 or dist / max(veh.v, 0.1) < p.gap_accept):
            return False
    return True

  # --- recording --------------------------------------------------------------------------
  def run(self, warmup_steps: int, steps: int) -> np.ndarray:
    """Steps `warmup_steps` unrecorded, then records `steps` states: tracks [A, steps, 10]."""
    for _ in range(warmup_steps):
      self.step()
    rows = []
    for k in range(steps):
      rows.append(self.record())
      if k < steps - 1:
        self.step()
    return np.stack(rows, 1)

  def record(self):
    """States of all agents now: [A, 10]."""
    rows = []
    gone = self.hidden if self.step_index > self.switch_step + 1 else frozenset()   # after now
    for k, veh in enumerate(self.all_veh):
      x, y, h = self.position(veh)
      off_map = (veh.ended and veh.s > veh.offsets[-1]) or k in gone
      rows.append([x, y, h, veh.v * np.cos(h), veh.v * np.sin(h), veh.length, veh.width, 1.5,
                   0.0 if off_map else 1.0, VEHICLE])
    for k, p in enumerate(self.all_ped):
      d = (p.end - p.start) / p.length
      xy = p.start + min(p.s, p.length) * d
      v = p.v if p.state == 1 else 0.0
      rows.append([xy[0], xy[1], np.arctan2(d[1], d[0]), v * d[0], v * d[1], 0.6, 0.6, 1.7,
                   0.0 if len(self.all_veh) + k in gone else 1.0, PEDESTRIAN])
    return np.array(rows)
