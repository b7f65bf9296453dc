"""Checks of generated scenes, shared by the tests and bench/data.py."""
import numpy as np

from jaxplan.geometry import box_corners, boxes_overlap
from jaxplan.data.synthetic import generate_scene
from jaxplan.scene import HEADING, LENGTH, TYPE, VEHICLE, VX, VY, WIDTH, X, Y


def _corners(scene):
  tr = scene.tracks
  return box_corners(tr[..., X], tr[..., Y], tr[..., HEADING], tr[..., LENGTH], tr[..., WIDTH])


def ev_collision_steps(scene):
  """[(agent, step)] where the EV's box overlaps a valid agent's box."""
  c, v = _corners(scene), scene.valid
  e = scene.sdc_index
  hit = boxes_overlap(c[e:e + 1], c) & v[e:e + 1] & v
  hit[e] = False
  return [tuple(x) for x in np.argwhere(hit)]


def overlaps_at(scene, step):
  """Pairs (i, j), i < j, of valid agents whose boxes overlap at `step`."""
  c, v = _corners(scene)[:, step], scene.valid[:, step]
  hit = boxes_overlap(c[:, None], c[None]) & v[:, None] & v[None]
  return [(i, j) for i, j in np.argwhere(np.triu(hit, 1))]


def vehicle_kinematics(scene):
  """Max |acc| (m/s^2) and |yaw rate| (rad/s) over vehicles, from the logged states."""
  tr, v = scene.tracks, scene.valid
  veh = tr[:, 0, TYPE] == VEHICLE
  both = v[:, 1:] & v[:, :-1] & veh[:, None]
  speed = np.hypot(tr[..., VX], tr[..., VY])
  acc = np.abs(np.diff(speed, axis=1)) / scene.dt
  yaw = np.abs(np.diff(np.unwrap(tr[..., HEADING], axis=1), axis=1)) / scene.dt
  return float(acc[both].max(initial=0.0)), float(yaw[both].max(initial=0.0))


def lane_offsets(scene, lane_width=3.5):
  """Per valid vehicle state: distance to the nearest lane centre, and whether a state farther
  than 1.5 m sits between two parallel lanes (a lane change: d1 + d2 ~ lane width)."""
  pts, owner = [], []
  for k, lane in enumerate(scene.lanes):
    pts.append(lane.polyline)
    owner.append(np.full(len(lane.polyline), k))
  pts, owner = np.concatenate(pts), np.concatenate(owner)
  tr, v = scene.tracks, scene.valid
  veh = (tr[:, :, TYPE] == VEHICLE) & v
  xy = tr[veh][:, [X, Y]]
  d = np.linalg.norm(xy[:, None] - pts[None], axis=-1)
  best = d.min(1)
  nearest_lane = owner[d.argmin(1)]
  other = np.where(owner[None] == nearest_lane[:, None], np.inf, d).min(1)
  between = np.abs(best + other - lane_width) < 0.3
  return best, between


def future_endpoint_modes(seed, num_futures=6, threshold=2.0, layout=None, current_index=19):
  """Re-simulates the future of one scene with `num_futures` seeds.

  Returns (past_identical, max number of endpoint clusters over agents valid at the current
  step), clusters formed by single linkage at `threshold` metres on the final positions.
  """
  scenes = [generate_scene(seed, future_seed=k, layout=layout, current_index=current_index)
            for k in range(num_futures)]
  ref = scenes[0]
  past = all(np.array_equal(s.tracks[:, :current_index + 1], ref.tracks[:, :current_index + 1])
             for s in scenes)
  best = 1
  for a in range(ref.tracks.shape[0]):
    if a == ref.sdc_index or not ref.valid[a, current_index]:
      continue
    ends = [s.tracks[a, -1, [X, Y]] for s in scenes if s.valid[a, -1]]
    if len(ends) < 2:
      continue
    best = max(best, _clusters(np.array(ends), threshold))
  return past, best


def _clusters(points, threshold):
  n = len(points)
  parent = list(range(n))

  def find(i):
    while parent[i] != i:
      parent[i] = parent[parent[i]]
      i = parent[i]
    return i
  d = np.linalg.norm(points[:, None] - points[None], axis=-1)
  for i in range(n):
    for j in range(i + 1, n):
      if d[i, j] <= threshold:
        parent[find(i)] = find(j)
  return len({find(i) for i in range(n)})
