import os

import numpy as np
import pytest

from jaxplan.data.tfrecord import TFRecordError, TFRecordReader, masked_crc, read_records, write_records

REAL = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data', 'real', 'waymo')


def test_masked_crc_known_value():
  # CRC-32C("123456789") = 0xE3069283 (the standard check value), then masked
  c = 0xE3069283
  assert masked_crc(b'123456789') == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_round_trip(tmp_path):
  recs = [b'', b'a', bytes(range(256)) * 40, os.urandom(1000)]
  write_records(tmp_path / 'x.tfrecord', recs)
  assert read_records(tmp_path / 'x.tfrecord') == recs


def _three(tmp_path):
  path = tmp_path / 'three.tfrecord'
  write_records(path, [b'first record', b'second record!', b'third'])
  return path


def test_flipped_data_byte_names_file_record_and_offset(tmp_path):
  path = _three(tmp_path)
  raw = bytearray(path.read_bytes())
  second = 16 + len(b'first record')            # byte offset of record 1
  raw[second + 12 + 3] ^= 0x01                   # a byte inside record 1's data
  path.write_bytes(bytes(raw))
  with pytest.raises(TFRecordError, match=rf'three.tfrecord: record 1 at byte {second}: data CRC'):
    read_records(path)
  reader = TFRecordReader(str(path), skip_corrupt=True)
  assert list(reader) == [b'first record', b'third'] and reader.skipped == 1


def test_truncated_zero_length_and_random_files(tmp_path):
  path = _three(tmp_path)
  raw = path.read_bytes()
  path.write_bytes(raw[:-3])
  with pytest.raises(TFRecordError, match='record 2 .*truncated record'):
    read_records(path)
  reader = TFRecordReader(str(path), skip_corrupt=True)
  assert list(reader) == [b'first record', b'second record!'] and reader.skipped == 1
  empty = tmp_path / 'empty.tfrecord'
  empty.write_bytes(b'')
  assert read_records(empty) == []
  junk = tmp_path / 'junk.tfrecord'
  junk.write_bytes(np.random.default_rng(0).bytes(5000))
  with pytest.raises(TFRecordError, match='record 0 at byte 0: length CRC mismatch'):
    read_records(junk)
  reader = TFRecordReader(str(junk), skip_corrupt=True)
  assert list(reader) == [] and reader.skipped == 1
  short = tmp_path / 'short.tfrecord'
  short.write_bytes(b'\x01\x02\x03')
  with pytest.raises(TFRecordError, match='truncated header'):
    read_records(short)


@pytest.mark.skipif(not os.path.isdir(REAL), reason='../shared/data/real/waymo not present')
def test_real_womd_files_have_valid_framing():
  for name in ('motion_data_one_scenario.tfrecord', 'motion_data_one_example.tfrecord'):
    recs = read_records(os.path.join(REAL, name))
    assert len(recs) == 1 and len(recs[0]) > 100_000
