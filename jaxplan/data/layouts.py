"""Procedural road layouts for the synthetic source: lanes, lane relations and crosswalks.

Right-hand traffic, lane width 3.5 m, centre lines sampled every `spacing` metres. Every layout
returns a `Layout`; `traffic.py` drives agents over it.
"""
import dataclasses

import numpy as np

from jaxplan.scene import Lane

MPH = 0.44704
LIMITS = (20 * MPH, 25 * MPH, 30 * MPH, 35 * MPH)   # m/s
LANE_WIDTH = 3.5
TURN_LAT_ACC = 2.5                                    # m/s^2 used to cap speed on connectors


@dataclasses.dataclass
class Layout:
  name: str
  lanes: list                # Lane
  crosswalks: list           # [4, 2] polygons
  entries: list              # lane ids where traffic may start
  junction: bool             # has conflicting connectors (multimodal routes)


def resample(points, spacing):
  """Resamples a polyline [P, 2] at fixed arc length (keeps both ends). [P', 2]"""
  seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
  s = np.r_[0.0, np.cumsum(seg)]
  n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
  t = np.linspace(0.0, s[-1], n)
  return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], -1)


def bezier(p0, h0, p3, h3, n=200):
  """Cubic Bezier from p0 (heading vector h0) to p3 (heading h3). [n, 2]"""
  c = 0.4 * np.linalg.norm(p3 - p0)
  p1, p2 = p0 + c * h0, p3 - c * h3
  t = np.linspace(0, 1, n)[:, None]
  return ((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3)


def curvature_limit(points, limit):
  """Speed limit capped by sqrt(a_lat / max curvature) on a polyline."""
  d1 = np.gradient(points, axis=0)
  d2 = np.gradient(d1, axis=0)
  k = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
      np.linalg.norm(d1, axis=1) ** 3, 1e-9)
  kmax = float(np.max(k[2:-2])) if len(k) > 4 else 0.0
  return float(min(limit, np.sqrt(TURN_LAT_ACC / kmax))) if kmax > 1e-4 else float(limit)


class _Builder:
  def __init__(self, spacing):
    self.spacing = spacing
    self.lanes = {}
    self.next_id = 100

  def add(self, points, limit, lane_type=2):
    lid = self.next_id
    self.next_id += 1
    self.lanes[lid] = dict(polyline=resample(np.asarray(points, float), self.spacing),
                           speed_limit=float(limit), lane_type=lane_type, successors=[],
                           predecessors=[], left=[], right=[])
    return lid

  def connect(self, a, b):
    self.lanes[a]['successors'].append(b)
    self.lanes[b]['predecessors'].append(a)

  def neighbours(self, left, right):
    """left is the left neighbour of right (same direction)."""
    self.lanes[right]['left'].append(left)
    self.lanes[left]['right'].append(right)

  def build(self):
    return [Lane(id=i, polyline=d['polyline'], speed_limit=d['speed_limit'],
                 lane_type=d['lane_type'], successors=tuple(d['successors']),
                 predecessors=tuple(d['predecessors']), left=tuple(d['left']),
                 right=tuple(d['right'])) for i, d in self.lanes.items()]


def _rect(centre, along, across, half_along, half_across):
  a, c = np.asarray(along), np.asarray(across)
  return np.array([centre + sa * half_along * a + sc * half_across * c
                   for sa, sc in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def junction(rng, arms=(0, 1, 2, 3), lanes_per_dir=None, arm_length=70.0, spacing=0.5):
  """A 4-way (or, with 3 arms, T) junction with left / straight / right connectors and
  crosswalks on every arm. Arms: 0 east, 1 north, 2 west, 3 south."""
  k_lanes = lanes_per_dir or int(rng.integers(1, 3))
  w = LANE_WIDTH
  half = k_lanes * w + 3.0
  b = _Builder(spacing)
  inc, out = {}, {}
  limits = {i: float(rng.choice(LIMITS[:3])) for i in arms}
  for i in arms:
    ang = i * np.pi / 2
    d = np.array([np.cos(ang), np.sin(ang)])
    n = np.array([-d[1], d[0]])
    inc[i], out[i] = [], []
    for k in range(k_lanes):
      off = (k + 0.5) * w
      inc[i].append(b.add([d * (half + arm_length) + n * off, d * half + n * off], limits[i]))
      out[i].append(b.add([d * half - n * off, d * (half + arm_length) - n * off], limits[i]))
    for k in range(1, k_lanes):   # k = 0 is the innermost (leftmost for the driver)
      b.neighbours(inc[i][k - 1], inc[i][k])
      b.neighbours(out[i][k - 1], out[i][k])
  crosswalks = []
  for i in arms:
    ang = i * np.pi / 2
    d = np.array([np.cos(ang), np.sin(ang)])
    n = np.array([-d[1], d[0]])
    crosswalks.append(_rect(d * (half + 2.0), d, n, 1.5, k_lanes * w + 1.0))
    for j, turn in (((i + 1) % 4, 'right'), ((i + 2) % 4, 'straight'), ((i + 3) % 4, 'left')):
      if j not in arms:
        continue
      pairs = {'right': [(k_lanes - 1, k_lanes - 1)], 'left': [(0, 0)],
               'straight': [(k, k) for k in range(k_lanes)]}[turn]
      for ki, ko in pairs:
        p0 = b.lanes[inc[i][ki]]['polyline'][-1]
        p3 = b.lanes[out[j][ko]]['polyline'][0]
        h0 = -d
        h3 = np.array([np.cos(j * np.pi / 2), np.sin(j * np.pi / 2)])
        pts = bezier(p0, h0, p3, h3)
        lid = b.add(pts, curvature_limit(pts, min(limits[i], limits[j])))
        b.connect(inc[i][ki], lid)
        b.connect(lid, out[j][ko])
  name = 'junction4' if len(arms) == 4 else 'tjunction'
  return Layout(name, b.build(), crosswalks, [l for i in arms for l in inc[i]], True)


def straight_road(rng, lanes_per_dir=None, length=300.0, spacing=0.5):
  """A straight road along x with lanes in both directions and one mid-block crosswalk."""
  k_lanes = lanes_per_dir or int(rng.integers(2, 4))
  w = LANE_WIDTH
  b = _Builder(spacing)
  limit = float(rng.choice(LIMITS[1:]))
  east, west = [], []
  for k in range(k_lanes):
    y = (k + 0.5) * w
    east.append(b.add([[-length / 2, -y], [length / 2, -y]], limit))
    west.append(b.add([[length / 2, y], [-length / 2, y]], limit))
  for k in range(1, k_lanes):
    b.neighbours(east[k - 1], east[k])
    b.neighbours(west[k - 1], west[k])
  x_cw = float(rng.uniform(25, 60))
  cw = [_rect(np.array([x_cw, 0.0]), np.array([1.0, 0]), np.array([0, 1.0]), 1.5,
              k_lanes * w + 1.0)]
  return Layout('straight', b.build(), cw, east + west, False)


def merge(rng, length=300.0, spacing=0.5):
  """Two lanes each way and an on-ramp joining the rightmost eastbound lane at x = 0."""
  w = LANE_WIDTH
  b = _Builder(spacing)
  limit = float(rng.choice(LIMITS[2:]))
  inner = b.add([[-length / 2, -0.5 * w], [length / 2, -0.5 * w]], limit)
  up = b.add([[-length / 2, -1.5 * w], [0.0, -1.5 * w]], limit)
  down = b.add([[0.0, -1.5 * w], [length / 2, -1.5 * w]], limit)
  west = [b.add([[length / 2, (k + 0.5) * w], [-length / 2, (k + 0.5) * w]], limit)
          for k in range(2)]
  b.connect(up, down)
  b.neighbours(inner, up)
  b.neighbours(inner, down)
  b.neighbours(west[0], west[1])
  start = np.array([-length / 2, -1.5 * w - 40.0])
  ramp_pts = np.r_[resample(np.array([start, [-90.0, start[1]]]), 1.0),
                   bezier(np.array([-90.0, start[1]]), np.array([1.0, 0]), np.array([0.0, -1.5 * w]),
                          np.array([1.0, 0]))[1:]]
  ramp = b.add(ramp_pts, curvature_limit(ramp_pts, limit * 0.8))
  b.connect(ramp, down)
  return Layout('merge', b.build(), [], [inner, up, ramp] + west, True)


LAYOUTS = {
    'junction4': lambda rng: junction(rng),
    'tjunction': lambda rng: junction(rng, arms=(0, 2, 3)),
    'straight': straight_road,
    'merge': merge,
}
