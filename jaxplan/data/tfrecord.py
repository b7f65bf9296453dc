"""TFRecord framing, read and written without TensorFlow.

Each record is  uint64 length (LE) | uint32 masked_crc32c(length bytes) | data | uint32
masked_crc32c(data), with masked(c) = ((c >> 15 | c << 17) + 0xa282ead8) mod 2^32 and CRC-32C
(Castagnoli). Reading checks both CRCs; a corrupt length or data CRC or a truncated record raises
`TFRecordError` naming the file, the record index and the byte offset, or, with skip_corrupt=True,
is counted in `reader.skipped` (reading stops at a bad length, since the framing is lost there).
"""
import dataclasses
import struct

import crc32c

_MASK_DELTA = 0xA282EAD8


class TFRecordError(ValueError):
  """A framing or checksum error at a named file, record index and byte offset."""


def masked_crc(data: bytes) -> int:
  c = crc32c.crc32c(data)
  return (((c >> 15) | (c << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclasses.dataclass
class TFRecordReader:
  """Iterates the records of one file: `for data in TFRecordReader(path): ...`."""
  path: str
  skip_corrupt: bool = False
  skipped: int = 0
  reasons: list = dataclasses.field(default_factory=list)

  def __iter__(self):
    with open(self.path, 'rb') as f:
      index, offset = 0, 0
      while True:
        header = f.read(12)
        if not header:
          return
        if len(header) < 12:
          self._bad(index, offset, f'truncated header ({len(header)} of 12 bytes)', fatal=True)
          return
        length, length_crc = struct.unpack('<QI', header)
        if masked_crc(header[:8]) != length_crc:
          self._bad(index, offset, 'length CRC mismatch (corrupt length)', fatal=True)
          return
        data = f.read(length)
        footer = f.read(4)
        if len(data) < length or len(footer) < 4:
          self._bad(index, offset, f'truncated record (needs {length + 16} bytes, file ends '
                    f'after {12 + len(data) + len(footer)})', fatal=True)
          return
        if masked_crc(data) != struct.unpack('<I', footer)[0]:
          self._bad(index, offset, 'data CRC mismatch (corrupt record)', fatal=False)
        else:
          yield data
        index += 1
        offset += 16 + length

  def _bad(self, index, offset, why, fatal):
    msg = f'{self.path}: record {index} at byte {offset}: {why}'
    if not self.skip_corrupt:
      raise TFRecordError(msg)
    self.skipped += 1
    self.reasons.append(msg)
    del fatal   # a bad length ends the file either way: the framing after it is unknown


def read_records(path, skip_corrupt=False):
  """All records of a file as a list of bytes (see TFRecordReader)."""
  return list(TFRecordReader(path, skip_corrupt=skip_corrupt))


def write_records(path, records):
  """Writes an iterable of bytes as a TFRecord file."""
  with open(path, 'wb') as f:
    for data in records:
      header = struct.pack('<Q', len(data))
      f.write(header)
      f.write(struct.pack('<I', masked_crc(header)))
      f.write(data)
      f.write(struct.pack('<I', masked_crc(data)))
