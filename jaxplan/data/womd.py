"""Waymo Open Motion `Scenario` records -> Scene, with no TensorFlow and no Waymo wheel.

`load_womd(path)` yields one Scene per record of a TFRecord file of Scenario protos (WOMD's
`scenario/` format). A file in WOMD's `tf_example` format is recognised and refused with a
clear message. Headings are wrapped (WOMD's are not, despite the proto comment), speed limits
converted from mph, 1-point lanes and dangling lane ids dropped with counts (Scene.build).
Road lines and edges become `Scene.boundaries` (edge types offset by 8, as DIPP), stop signs
`Scene.stop_signs`; lane neighbours keep their ids (index ranges are not kept).
"""
import numpy as np
from google.protobuf.message import DecodeError

from jaxplan.data.tfrecord import TFRecordReader
from jaxplan.data.womd_schema import Example, Scenario
from jaxplan.scene import Boundary, Lane, Scene, StopSign

MPH = 0.44704


class WomdFormatError(ValueError):
  """A record that is not a WOMD Scenario, named by file and record."""


def _is_tf_example(data):
  try:
    ex = Example()
    ex.ParseFromString(data)
    return len(ex.features.feature) > 0
  except DecodeError:
    return False


def parse_scenario(data: bytes, source: str = '<bytes>') -> Scene:
  msg = Scenario()
  try:
    msg.ParseFromString(data)
  except DecodeError as e:
    if _is_tf_example(data):
      raise WomdFormatError(
          f'{source}: this is a tf.train.Example (WOMD "tf_example" format), not a Scenario; '
          f'convert the "scenario/" files of WOMD instead') from e
    raise WomdFormatError(f'{source}: not a WOMD Scenario proto ({e})') from e
  if not msg.tracks:
    raise WomdFormatError(f'{source}: Scenario {msg.scenario_id!r} has no tracks')
  steps = max(len(t.states) for t in msg.tracks)
  tracks = np.zeros((len(msg.tracks), steps, 10))
  for a, t in enumerate(msg.tracks):
    for s, st in enumerate(t.states):
      tracks[a, s] = (st.center_x, st.center_y, st.heading, st.velocity_x, st.velocity_y,
                      st.length, st.width, st.height, float(st.valid), t.object_type)
    tracks[a, len(t.states):, 9] = t.object_type
  ts = np.asarray(msg.timestamps_seconds)
  dt = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.1
  dt = round(dt, 2) if abs(dt - 0.1) < 0.02 else dt
  lanes, crosswalks, boundaries, stop_signs = [], [], [], []
  for f in msg.map_features:
    if f.HasField('lane'):
      ln = f.lane
      lanes.append(Lane(id=int(f.id), polyline=np.array([(p.x, p.y) for p in ln.polyline]).reshape(-1, 2),
                        speed_limit=float(ln.speed_limit_mph) * MPH, lane_type=int(ln.type),
                        successors=tuple(int(i) for i in ln.exit_lanes),
                        predecessors=tuple(int(i) for i in ln.entry_lanes),
                        left=tuple(int(n.feature_id) for n in ln.left_neighbors),
                        right=tuple(int(n.feature_id) for n in ln.right_neighbors)))
    elif f.HasField('crosswalk'):
      crosswalks.append(np.array([(p.x, p.y) for p in f.crosswalk.polygon]).reshape(-1, 2))
    elif f.HasField('road_line') or f.HasField('road_edge'):
      line = f.road_line if f.HasField('road_line') else f.road_edge
      typ = int(line.type) + (0 if f.HasField('road_line') else 8)
      boundaries.append(Boundary(int(f.id), np.array([(p.x, p.y) for p in line.polyline]), typ))
    elif f.HasField('stop_sign'):
      stop_signs.append(StopSign(np.array([f.stop_sign.position.x, f.stop_sign.position.y]),
                                 tuple(int(i) for i in f.stop_sign.lane)))
  signals = {}
  for s, dms in enumerate(msg.dynamic_map_states):
    for ls in dms.lane_states:
      signals.setdefault(int(ls.lane), np.zeros(steps, np.int64))[s] = ls.state
  try:
    return Scene.build(tracks=tracks, track_ids=np.array([t.id for t in msg.tracks]),
                       sdc_index=int(msg.sdc_track_index), dt=dt,
                       current_index=int(msg.current_time_index), lanes=lanes,
                       crosswalks=crosswalks, signals=signals or None,
                       boundaries=boundaries, stop_signs=stop_signs,
                       scenario_id=str(msg.scenario_id))
  except ValueError as e:
    raise WomdFormatError(f'{source}: {e}') from e


def load_womd(path, skip_corrupt: bool = False):
  """Yields Scenes from a TFRecord file of Scenario protos; errors name file and record."""
  reader = TFRecordReader(str(path), skip_corrupt=skip_corrupt)
  for i, data in enumerate(reader):
    yield parse_scenario(data, source=f'{path}: record {i}')


def scene_to_scenario_bytes(scene: Scene) -> bytes:
  """Serialises a Scene as a WOMD Scenario (for tests and our own shards)."""
  msg = Scenario(scenario_id=scene.scenario_id, sdc_track_index=scene.sdc_index,
                 current_time_index=scene.current_index)
  msg.timestamps_seconds.extend(float(i * scene.dt) for i in range(scene.num_steps))
  for a in range(scene.tracks.shape[0]):
    t = msg.tracks.add(id=int(scene.track_ids[a]), object_type=int(scene.tracks[a, 0, 9]))
    for row in scene.tracks[a]:
      t.states.add(center_x=row[0], center_y=row[1], heading=row[2], velocity_x=row[3],
                   velocity_y=row[4], length=row[5], width=row[6], height=row[7],
                   valid=bool(row[8] > 0.5))
  for lane in scene.lanes:
    f = msg.map_features.add(id=lane.id)
    f.lane.speed_limit_mph = lane.speed_limit / MPH
    f.lane.type = lane.lane_type
    for x, y in lane.polyline:
      f.lane.polyline.add(x=x, y=y)
    f.lane.exit_lanes.extend(lane.successors)
    f.lane.entry_lanes.extend(lane.predecessors)
    for n in lane.left:
      f.lane.left_neighbors.add(feature_id=n)
    for n in lane.right:
      f.lane.right_neighbors.add(feature_id=n)
  for b in scene.boundaries:
    f = msg.map_features.add(id=b.id)
    line = f.road_edge if b.type > 8 else f.road_line
    line.type = b.type - 8 if b.type > 8 else b.type
    for x, y in b.polyline:
      line.polyline.add(x=x, y=y)
  next_id = max([l.id for l in scene.lanes] + [b.id for b in scene.boundaries], default=0) + 1
  for i, ss in enumerate(scene.stop_signs):
    f = msg.map_features.add(id=next_id + len(scene.crosswalks) + i)
    f.stop_sign.position.x, f.stop_sign.position.y = float(ss.position[0]), float(ss.position[1])
    f.stop_sign.lane.extend(ss.lanes)
  for i, cw in enumerate(scene.crosswalks):
    f = msg.map_features.add(id=next_id + i)
    for x, y in cw:
      f.crosswalk.polygon.add(x=x, y=y)
  if scene.signals:
    for s in range(scene.num_steps):
      dms = msg.dynamic_map_states.add()
      for lane, states in scene.signals.items():
        dms.lane_states.add(lane=lane, state=int(states[s]))
  return msg.SerializeToString()
