"""Argoverse 2 motion-forecasting scenarios (parquet + log_map_archive JSON) -> Scene.

pyarrow and json only (the `av2` package pulls in torch and more; see DESIGN.md section 5).
Ragged tracks are padded with validity; the "AV" track is the EV; object types map to WOMD's
numbering (vehicle/bus -> 1, pedestrian -> 2, cyclist/motorcyclist -> 3); static, background
and riderless bicycles are kept as valid obstacles of type 0 (other), never as agents of a known
type. Lane ids outside the cropped map are dropped with a count (`scene.dropped`). Unknown
columns are ignored; a missing column raises naming the file and column. AV2's string track ids
become row indices (the "AV" row is `sdc_index`); the current step is 49 (5 s observed).
"""
import glob
import json
import os

import numpy as np
import pyarrow.parquet as pq

from jaxplan.scene import CYCLIST, PEDESTRIAN, UNSET, URBAN_SPEED_LIMIT, VEHICLE, Lane, Scene

TYPES = {'vehicle': VEHICLE, 'bus': VEHICLE, 'pedestrian': PEDESTRIAN, 'cyclist': CYCLIST,
         'motorcyclist': CYCLIST}
SIZES = {VEHICLE: (4.5, 2.0), PEDESTRIAN: (0.6, 0.6), CYCLIST: (1.8, 0.7), UNSET: (1.0, 1.0)}
COLUMNS = ('track_id', 'object_type', 'timestep', 'position_x', 'position_y', 'heading',
           'velocity_x', 'velocity_y', 'scenario_id', 'num_timestamps')
LANE_TYPES = {'VEHICLE': 2, 'BUS': 2, 'BIKE': 3}
# AV2 maps carry no speed limits; urban 25 mph is assumed for every lane (documented choice).
DEFAULT_SPEED_LIMIT = URBAN_SPEED_LIMIT


def load_av2(scenario_dir) -> Scene:
  """Reads scenario_<id>.parquet and log_map_archive_<id>.json from one directory."""
  pq_files = glob.glob(os.path.join(scenario_dir, 'scenario_*.parquet'))
  map_files = glob.glob(os.path.join(scenario_dir, 'log_map_archive_*.json'))
  if len(pq_files) != 1 or len(map_files) != 1:
    raise ValueError(f'{scenario_dir}: expected one scenario_*.parquet and one '
                     f'log_map_archive_*.json, found {len(pq_files)} and {len(map_files)}')
  table = pq.read_table(pq_files[0])
  missing = [c for c in COLUMNS if c not in table.schema.names]
  if missing:
    raise ValueError(f'{pq_files[0]}: missing column(s) {missing}')
  if table.num_rows == 0:
    raise ValueError(f'{pq_files[0]}: the scenario has no rows')
  cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in COLUMNS}
  steps = int(cols['num_timestamps'][0])
  ids = list(dict.fromkeys(cols['track_id']))       # first-seen order
  if 'AV' not in ids:
    raise ValueError(f'{pq_files[0]}: no track_id "AV" (the ego vehicle)')
  row_of = {t: i for i, t in enumerate(ids)}
  tracks = np.zeros((len(ids), steps, 10))
  a = np.array([row_of[t] for t in cols['track_id']])
  s = cols['timestep'].astype(int)
  if s.min() < 0 or s.max() >= steps:
    raise ValueError(f'{pq_files[0]}: timestep outside [0, {steps})')
  flat = a * steps + s
  uniq, count = np.unique(flat, return_counts=True)
  if (count > 1).any():
    dup = int(uniq[np.argmax(count > 1)])
    raise ValueError(f'{pq_files[0]}: {int((count > 1).sum())} duplicate (track_id, timestep) '
                     f'rows, e.g. track {ids[dup // steps]!r} at timestep {dup % steps}')
  kind = np.array([TYPES.get(str(o), UNSET) for o in cols['object_type']])
  size = np.array([SIZES[k] for k in kind])
  tracks[a, s, 0], tracks[a, s, 1] = cols['position_x'], cols['position_y']
  tracks[a, s, 2] = cols['heading']
  tracks[a, s, 3], tracks[a, s, 4] = cols['velocity_x'], cols['velocity_y']
  tracks[a, s, 5], tracks[a, s, 6], tracks[a, s, 7] = size[:, 0], size[:, 1], 1.5
  tracks[a, s, 8] = 1.0
  tracks[a, :, 9] = kind[:, None]
  try:
    with open(map_files[0]) as f:
      amap = json.load(f)
  except json.JSONDecodeError as e:
    raise ValueError(f'{map_files[0]}: not a valid map JSON ({e})') from None
  if not isinstance(amap, dict):
    raise ValueError(f'{map_files[0]}: not a map archive (top level is {type(amap).__name__})')
  lanes = []
  for key, seg in amap.get('lane_segments', {}).items():
    if not seg.get('centerline'):
      raise ValueError(f'{map_files[0]}: lane segment {key} has no centerline')
    nb = lambda k: (int(seg[k]),) if seg.get(k) is not None else ()
    lanes.append(Lane(id=int(seg['id']),
                      polyline=np.array([(p['x'], p['y']) for p in seg['centerline']]).reshape(-1, 2),
                      speed_limit=DEFAULT_SPEED_LIMIT, lane_type=LANE_TYPES.get(seg.get('lane_type'), 0),
                      successors=tuple(int(i) for i in seg.get('successors', [])),
                      predecessors=tuple(int(i) for i in seg.get('predecessors', [])),
                      left=nb('left_neighbor_id'), right=nb('right_neighbor_id')))
  crosswalks = []
  for pc in amap.get('pedestrian_crossings', {}).values():
    e1, e2 = pc['edge1'], pc['edge2']
    crosswalks.append(np.array([(e1[0]['x'], e1[0]['y']), (e1[1]['x'], e1[1]['y']),
                                (e2[1]['x'], e2[1]['y']), (e2[0]['x'], e2[0]['y'])]))
  return Scene.build(tracks=tracks, track_ids=np.arange(len(ids)), sdc_index=row_of['AV'],
                     dt=0.1, current_index=49, lanes=lanes, crosswalks=crosswalks,
                     scenario_id=str(cols['scenario_id'][0]))
