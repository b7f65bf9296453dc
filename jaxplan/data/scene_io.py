"""On-disk format for Scenes: one compressed `.npz` per scene.

Keys (A agents, S steps, L lanes, C crosswalks):
  tracks [A, S, 10] float64, track_ids [A] int64, sdc_index, dt, current_index (scalars),
  scenario_id (str), lane_ids [L], lane_speed_limits [L], lane_types [L],
  lane_points [sum P, 2] with lane_splits [L + 1] (lane i is points[splits[i]:splits[i+1]]),
  lane_<rel> / lane_<rel>_splits for rel in successors, predecessors, left, right (ragged id lists),
  crosswalk_points [sum Q, 2] with crosswalk_splits [C + 1], dropped_keys / dropped_counts,
  boundary_points / boundary_splits / boundary_ids / boundary_types (road lines and edges),
  stop_sign_positions [K, 2] with stop_sign_lanes / stop_sign_lanes_splits.
Signals, when present: signal_lane_ids [G], signal_states [G, S].
"""
import numpy as np

from jaxplan.scene import Boundary, Lane, Scene, StopSign

RELATIONS = ('successors', 'predecessors', 'left', 'right')


def _ragged(items):
  splits = np.r_[0, np.cumsum([len(x) for x in items])].astype(np.int64)
  flat = np.concatenate([np.asarray(x) for x in items]) if items else np.zeros((0,))
  return flat, splits


def save_scene(path, scene: Scene):
  out = dict(tracks=scene.tracks, track_ids=np.asarray(scene.track_ids, np.int64),
             sdc_index=scene.sdc_index, dt=scene.dt, current_index=scene.current_index,
             scenario_id=np.asarray(scene.scenario_id),
             lane_ids=np.array([l.id for l in scene.lanes], np.int64),
             lane_speed_limits=np.array([l.speed_limit for l in scene.lanes], np.float64),
             lane_types=np.array([l.lane_type for l in scene.lanes], np.int64))
  pts, splits = _ragged([l.polyline for l in scene.lanes])
  out['lane_points'], out['lane_splits'] = pts.reshape(-1, 2), splits
  for rel in RELATIONS:
    flat, sp = _ragged([np.asarray(getattr(l, rel), np.int64) for l in scene.lanes])
    out[f'lane_{rel}'], out[f'lane_{rel}_splits'] = flat.astype(np.int64), sp
  cw, cws = _ragged(list(scene.crosswalks))
  out['crosswalk_points'], out['crosswalk_splits'] = cw.reshape(-1, 2), cws
  bp, bs = _ragged([b.polyline for b in scene.boundaries])
  out['boundary_points'], out['boundary_splits'] = bp.reshape(-1, 2), bs
  out['boundary_ids'] = np.array([b.id for b in scene.boundaries], np.int64)
  out['boundary_types'] = np.array([b.type for b in scene.boundaries], np.int64)
  out['stop_sign_positions'] = np.array([s.position for s in scene.stop_signs], np.float64).reshape(-1, 2)
  sl, sls = _ragged([np.asarray(s.lanes, np.int64) for s in scene.stop_signs])
  out['stop_sign_lanes'], out['stop_sign_lanes_splits'] = sl.astype(np.int64), sls
  out['dropped_keys'] = np.array(list(scene.dropped.keys()), dtype=str)
  out['dropped_counts'] = np.array(list(scene.dropped.values()), np.int64)
  if scene.signals:
    out['signal_lane_ids'] = np.array(list(scene.signals.keys()), np.int64)
    out['signal_states'] = np.stack(list(scene.signals.values()))
  np.savez_compressed(path, **out)


def load_scene(path) -> Scene:
  """Reads a scene written by `save_scene`; a missing key raises ValueError naming file and key."""
  with np.load(path, allow_pickle=False) as z:
    def get(key):
      if key not in z.files:
        raise ValueError(f'{path}: not a jaxplan scene file (missing key {key!r})')
      return z[key]
    splits = get('lane_splits')
    pts = get('lane_points')
    rel = {r: (get(f'lane_{r}'), get(f'lane_{r}_splits')) for r in RELATIONS}
    lanes = []
    for i, lid in enumerate(get('lane_ids')):
      kw = {r: tuple(int(x) for x in f[s[i]:s[i + 1]]) for r, (f, s) in rel.items()}
      lanes.append(Lane(id=int(lid), polyline=pts[splits[i]:splits[i + 1]],
                        speed_limit=float(get('lane_speed_limits')[i]),
                        lane_type=int(get('lane_types')[i]), **kw))
    cwp, cws = get('crosswalk_points'), get('crosswalk_splits')
    crosswalks = tuple(cwp[cws[i]:cws[i + 1]] for i in range(len(cws) - 1))
    signals = None
    if 'signal_lane_ids' in z.files:
      signals = {int(k): v for k, v in zip(z['signal_lane_ids'], z['signal_states'])}
    dropped = {str(k): int(v) for k, v in zip(get('dropped_keys'), get('dropped_counts'))}
    boundaries, stop_signs = (), ()
    if 'boundary_points' in z.files:       # absent in files written before boundaries existed
      bp, bs = z['boundary_points'], z['boundary_splits']
      boundaries = tuple(Boundary(int(i), bp[bs[k]:bs[k + 1]], int(t)) for k, (i, t) in
                         enumerate(zip(z['boundary_ids'], z['boundary_types'])))
      sl, sls = z['stop_sign_lanes'], z['stop_sign_lanes_splits']
      stop_signs = tuple(StopSign(p, tuple(int(x) for x in sl[sls[k]:sls[k + 1]]))
                         for k, p in enumerate(z['stop_sign_positions']))
    return Scene(tracks=get('tracks'), track_ids=get('track_ids'), sdc_index=int(get('sdc_index')),
                 dt=float(get('dt')), current_index=int(get('current_index')), lanes=tuple(lanes),
                 crosswalks=crosswalks, signals=signals, boundaries=boundaries,
                 stop_signs=stop_signs, scenario_id=str(get('scenario_id')), dropped=dropped)
