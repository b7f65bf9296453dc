"""The EV's route (reference line) from the lanes its log passes through: navigation intent.

The lanes are found by matching every valid logged EV pose to the lane graph (a Viterbi pass
over nearby lanes, transitions allowed only along successor or left/right relations), so the
route follows lanes, never the logged positions themselves: changing only the EV's speed along
the same path leaves it unchanged. Past the last visited lane it continues along the most
straight successors, before the first one along the most straight predecessors, and straight
beyond the map.
"""
import numpy as np

from jaxplan.data.layouts import resample
from jaxplan.scene import HEADING, X, Y, wrap_angle


def _lane_tables(lanes):
  out = {}
  for lane in lanes:
    p = np.asarray(lane.polyline, float)
    d = np.diff(p, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(d, axis=1))]
    out[lane.id] = (p, np.r_[h, h[-1:]], cum)
  return out


def match_lanes(xy, heading, lanes, max_dist=6.0, max_heading=1.0):
  """Lane id per pose (Viterbi). xy [S, 2], heading [S] -> list of lane id (or None)."""
  tables = _lane_tables(lanes)
  by_id = {l.id: l for l in lanes}
  cands, costs = [], []
  for p, h in zip(xy, heading):
    cs, cc = [], []
    for lid, (pts, hd, _) in tables.items():
      d = np.linalg.norm(pts - p, axis=1)
      k = int(np.argmin(d))
      dh = abs(float(wrap_angle(hd[k] - h)))
      if d[k] < max_dist and dh < max_heading:
        cs.append(lid)
        cc.append(d[k] + 2.0 * dh)
    cands.append(cs)
    costs.append(np.array(cc))

  def trans(a, b):
    if a == b:
      return 0.0
    la = by_id[a]
    if b in la.successors:
      return 0.5
    if b in la.left or b in la.right:
      return 2.0
    return np.inf

  steps = [i for i, c in enumerate(cands) if c]
  if not steps:
    return [None] * len(xy)
  score = {lid: c for lid, c in zip(cands[steps[0]], costs[steps[0]])}
  back = []
  for i in steps[1:]:
    new, bp = {}, {}
    for lid, c in zip(cands[i], costs[i]):
      best, arg = np.inf, None
      for prev, sc in score.items():
        v = sc + trans(prev, lid)
        if v < best:
          best, arg = v, prev
      if arg is not None:
        new[lid], bp[lid] = best + c, arg
    if not new:            # no allowed transition: restart the chain here
      new = {lid: c for lid, c in zip(cands[i], costs[i])}
      bp = {lid: None for lid in new}
    score = new
    back.append(bp)
  lid = min(score, key=score.get)
  seq = [lid]
  for bp in reversed(back):
    prev = bp.get(lid)
    lid = prev if prev is not None else lid
    seq.append(lid)
  seq.reverse()
  out = [None] * len(xy)
  for i, l in zip(steps, seq):
    out[i] = l
  return out


def _straightest(lane_ids, by_id, tables, heading, at_start):
  best, arg = np.inf, None
  for lid in lane_ids:
    if lid not in tables:
      continue
    h = tables[lid][1][0 if at_start else -1]
    d = abs(float(wrap_angle(h - heading)))
    if d < best:
      best, arg = d, lid
  return arg


def route_polyline(scene, ahead=170.0, behind=30.0, blend=10.0):
  """World-frame route polyline [K, 2] along the lanes the EV's log passes through."""
  ev = scene.tracks[scene.sdc_index]
  valid = scene.valid[scene.sdc_index]
  tables = _lane_tables(scene.lanes)
  by_id = scene.lane_by_id()
  idx = np.where(valid)[0]
  matched = match_lanes(ev[idx][:, [X, Y]], ev[idx, HEADING], scene.lanes)
  steps = [(i, l) for i, l in zip(idx, matched) if l is not None]
  if not steps:
    raise ValueError(f'Scene {scene.scenario_id!r}: the EV log matches no lane; cannot build a '
                     f'route')
  seq = []                                    # (lane, enter point s or None, step)
  for i, l in steps:
    if not seq or seq[-1][0] != l:
      seq.append((l, i))
  pieces = []
  for k, (lid, step) in enumerate(seq):
    pts, _, cum = tables[lid]
    s_in, s_out = 0.0, cum[-1]
    if k > 0 and lid not in by_id[seq[k - 1][0]].successors:      # entered by a lane change
      s_in = min(float(cum[np.argmin(np.linalg.norm(pts - ev[step, [X, Y]], axis=1))]) + blend,
                 cum[-1])
    if k + 1 < len(seq) and seq[k + 1][0] not in by_id[lid].successors:   # left by a change
      s_out = max(float(cum[np.argmin(np.linalg.norm(pts - ev[seq[k + 1][1], [X, Y]], axis=1))])
                  - blend, s_in)
    keep = (cum >= s_in - 1e-9) & (cum <= s_out + 1e-9)
    pieces.append(pts[keep])
  # extend forward / backward along the straightest relations
  length_of = lambda ps: sum(float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) for p in ps)
  last = seq[-1][0]
  while length_of(pieces) < ahead + behind + 200.0:
    h_end = tables[last][1][-1]
    nxt = _straightest(by_id[last].successors, by_id, tables, h_end, at_start=True)
    if nxt is None or len(pieces) > 50:
      break
    pieces.append(tables[nxt][0])
    last = nxt
  first = seq[0][0]
  added = 0
  while added < behind + 50.0:
    h0 = tables[first][1][0]
    prv = _straightest(by_id[first].predecessors, by_id, tables, h0, at_start=False)
    if prv is None or len(pieces) > 60:
      break
    pieces.insert(0, tables[prv][0])
    added += tables[prv][2][-1]
    first = prv
  line = np.concatenate([p for p in pieces if len(p)])
  keep = np.r_[True, np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6]
  return line[keep]


def crop_route(line, position, num_points, spacing, behind):
  """Resamples a route polyline at `spacing`, projects `position` [2] on it and returns
  [num_points, 3] (x, y, heading) starting `behind` metres before it, extended straight."""
  line = resample(line, spacing / 4)
  seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
  cum = np.r_[0.0, np.cumsum(seg)]
  k = int(np.argmin(np.linalg.norm(line - position, axis=1)))
  s = cum[k] - behind + spacing * np.arange(num_points)
  d0 = (line[1] - line[0]) / max(seg[0], 1e-9)
  d1 = (line[-1] - line[-2]) / max(seg[-1], 1e-9)
  x = np.interp(s, cum, line[:, 0]) + np.minimum(s - cum[0], 0) * d0[0] + np.maximum(s - cum[-1], 0) * d1[0]
  y = np.interp(s, cum, line[:, 1]) + np.minimum(s - cum[0], 0) * d0[1] + np.maximum(s - cum[-1], 0) * d1[1]
  pts = np.stack([x, y], -1)
  d = np.gradient(pts, axis=0)
  return np.c_[pts, np.arctan2(d[:, 1], d[:, 0])]
