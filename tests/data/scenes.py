"""Hand-built scenes for data tests."""
import numpy as np

from jaxplan.scene import Lane, Scene, VEHICLE


def track(xs, ys, headings=0.0, speed=0.0, valid=True, length=4.5, width=2.0, kind=VEHICLE):
  xs, ys = np.asarray(xs, float), np.asarray(ys, float)
  s = len(xs)
  h = np.broadcast_to(np.asarray(headings, float), (s,))
  v = np.broadcast_to(np.asarray(speed, float), (s,))
  ok = np.broadcast_to(np.asarray(valid, bool), (s,))
  return np.stack([xs, ys, h, v * np.cos(h), v * np.sin(h), np.full(s, length), np.full(s, width),
                   np.full(s, 1.5), ok.astype(float), np.full(s, kind)], -1)


def straight_lanes(length=200.0, n=2, width=3.5, spacing=0.5):
  """n parallel eastbound lanes starting at x = -50, y = 0, -3.5, ...; split at x = 50."""
  lanes, lid = [], 1
  for k in range(n):
    y = -k * width
    xa = np.arange(-50.0, 50.0 + 1e-9, spacing)
    xb = np.arange(50.0, length - 50.0 + 1e-9, spacing)
    lanes.append(dict(id=lid, polyline=np.c_[xa, np.full_like(xa, y)], succ=[lid + 1]))
    lanes.append(dict(id=lid + 1, polyline=np.c_[xb, np.full_like(xb, y)], succ=[]))
    lid += 2
  out = []
  for i, d in enumerate(lanes):
    k = i // 2
    left = [d['id'] - 2] if k > 0 else []
    right = [d['id'] + 2] if k < n - 1 else []
    out.append(Lane(id=d['id'], polyline=d['polyline'], speed_limit=10.0,
                    successors=tuple(d['succ']), predecessors=((d['id'] - 1,) if i % 2 else ()),
                    left=tuple(left), right=tuple(right)))
  return out


def scene_from_tracks(tracks, lanes=None, current_index=19, crosswalks=()):
  tracks = np.stack(tracks)
  return Scene(tracks=tracks, track_ids=np.arange(len(tracks)) + 10, sdc_index=0, dt=0.1,
               current_index=current_index, lanes=tuple(lanes or straight_lanes()),
               crosswalks=tuple(crosswalks), scenario_id='hand-built')
