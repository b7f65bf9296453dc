"""Our own protobuf schema for the parts of WOMD's `Scenario` we read (no Waymo .proto files).

Field numbers follow ../shared/data/real/README.md (proto2, package waymo.open_dataset). Enums are
read as int32 (same varint wire format). Fields we do not declare (lidar 12, camera 13, the
unnamed 3) are skipped by the runtime as unknown fields. Also the minimal tf.train.Example
schema, only to recognise and reject files in WOMD's tf_example format.
"""
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_T = descriptor_pb2.FieldDescriptorProto
_SCALARS = {'double': _T.TYPE_DOUBLE, 'float': _T.TYPE_FLOAT, 'int32': _T.TYPE_INT32,
            'int64': _T.TYPE_INT64, 'bool': _T.TYPE_BOOL, 'string': _T.TYPE_STRING,
            'bytes': _T.TYPE_BYTES}

# message -> [(name, number, type or message name, repeated)]
_WOMD = {
    'ObjectState': [('center_x', 2, 'double', 0), ('center_y', 3, 'double', 0),
                    ('center_z', 4, 'double', 0), ('length', 5, 'float', 0), ('width', 6, 'float', 0),
                    ('height', 7, 'float', 0), ('heading', 8, 'float', 0),
                    ('velocity_x', 9, 'float', 0), ('velocity_y', 10, 'float', 0),
                    ('valid', 11, 'bool', 0)],
    'Track': [('id', 1, 'int32', 0), ('object_type', 2, 'int32', 0), ('states', 3, 'ObjectState', 1)],
    'MapPoint': [('x', 1, 'double', 0), ('y', 2, 'double', 0), ('z', 3, 'double', 0)],
    'TrafficSignalLaneState': [('lane', 1, 'int64', 0), ('state', 2, 'int32', 0),
                               ('stop_point', 3, 'MapPoint', 0)],
    'DynamicMapState': [('lane_states', 1, 'TrafficSignalLaneState', 1)],
    'BoundarySegment': [('lane_start_index', 1, 'int32', 0), ('lane_end_index', 2, 'int32', 0),
                        ('boundary_feature_id', 3, 'int64', 0), ('boundary_type', 4, 'int32', 0)],
    'LaneNeighbor': [('feature_id', 1, 'int64', 0), ('self_start_index', 2, 'int32', 0),
                     ('self_end_index', 3, 'int32', 0), ('neighbor_start_index', 4, 'int32', 0),
                     ('neighbor_end_index', 5, 'int32', 0), ('boundaries', 6, 'BoundarySegment', 1)],
    'LaneCenter': [('speed_limit_mph', 1, 'double', 0), ('type', 2, 'int32', 0),
                   ('interpolating', 3, 'bool', 0), ('polyline', 8, 'MapPoint', 1),
                   ('entry_lanes', 9, 'int64', 1), ('exit_lanes', 10, 'int64', 1),
                   ('left_neighbors', 11, 'LaneNeighbor', 1), ('right_neighbors', 12, 'LaneNeighbor', 1),
                   ('left_boundaries', 13, 'BoundarySegment', 1),
                   ('right_boundaries', 14, 'BoundarySegment', 1)],
    'RoadLine': [('type', 1, 'int32', 0), ('polyline', 2, 'MapPoint', 1)],
    'RoadEdge': [('type', 1, 'int32', 0), ('polyline', 2, 'MapPoint', 1)],
    'StopSign': [('lane', 1, 'int64', 1), ('position', 2, 'MapPoint', 0)],
    'Polygon': [('polygon', 1, 'MapPoint', 1)],
    'MapFeature': [('id', 1, 'int64', 0), ('lane', 3, 'LaneCenter', 0), ('road_line', 4, 'RoadLine', 0),
                   ('road_edge', 5, 'RoadEdge', 0), ('stop_sign', 7, 'StopSign', 0),
                   ('crosswalk', 8, 'Polygon', 0), ('speed_bump', 9, 'Polygon', 0),
                   ('driveway', 10, 'Polygon', 0)],
    'RequiredPrediction': [('track_index', 1, 'int32', 0), ('difficulty', 2, 'int32', 0)],
    'Scenario': [('timestamps_seconds', 1, 'double', 1), ('tracks', 2, 'Track', 1),
                 ('objects_of_interest', 4, 'int32', 1), ('scenario_id', 5, 'string', 0),
                 ('sdc_track_index', 6, 'int32', 0), ('dynamic_map_states', 7, 'DynamicMapState', 1),
                 ('map_features', 8, 'MapFeature', 1), ('current_time_index', 10, 'int32', 0),
                 ('tracks_to_predict', 11, 'RequiredPrediction', 1)],
}

_EXAMPLE = {
    'BytesList': [('value', 1, 'bytes', 1)],
    'FloatList': [('value', 1, 'float', 1)],
    'Int64List': [('value', 1, 'int64', 1)],
    'Feature': [('bytes_list', 1, 'BytesList', 0), ('float_list', 2, 'FloatList', 0),
                ('int64_list', 3, 'Int64List', 0)],
    'FeatureEntry': [('key', 1, 'string', 0), ('value', 2, 'Feature', 0)],
    'Features': [('feature', 1, 'FeatureEntry', 1)],
    'Example': [('features', 1, 'Features', 0)],
}


def _build(package, messages):
  fdp = descriptor_pb2.FileDescriptorProto(name=f'{package}.proto', package=package,
                                           syntax='proto2')
  for name, fields in messages.items():
    m = fdp.message_type.add(name=name)
    for fname, num, ftype, rep in fields:
      f = m.field.add(name=fname, number=num,
                      label=_T.LABEL_REPEATED if rep else _T.LABEL_OPTIONAL)
      if ftype in _SCALARS:
        f.type = _SCALARS[ftype]
      else:
        f.type = _T.TYPE_MESSAGE
        f.type_name = f'.{package}.{ftype}'
  pool = descriptor_pool.DescriptorPool()
  pool.Add(fdp)
  return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f'{package}.{n}'))
          for n in messages}


WOMD = _build('jaxplan_womd', _WOMD)
EXAMPLE = _build('jaxplan_tfexample', _EXAMPLE)
Scenario = WOMD['Scenario']
Example = EXAMPLE['Example']
