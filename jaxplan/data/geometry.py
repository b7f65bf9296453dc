"""Numpy geometry shared by the data code and its checks: oriented-box overlap."""
import numpy as np


def box_corners(x, y, heading, length, width):
  """Corners [..., 4, 2] of oriented boxes (all inputs broadcast)."""
  c, s = np.cos(heading), np.sin(heading)
  dx = np.stack([0.5 * length * c, 0.5 * length * s], -1)
  dy = np.stack([-0.5 * width * s, 0.5 * width * c], -1)
  ctr = np.stack([x, y], -1)
  return np.stack([ctr + dx + dy, ctr - dx + dy, ctr - dx - dy, ctr + dx - dy], -2)


def boxes_overlap(a, b):
  """Separating-axis test for convex quads a, b [..., 4, 2] -> bool [...] (touching counts)."""
  def axes(p):
    e = np.roll(p, -1, -2) - p
    return np.stack([-e[..., 1], e[..., 0]], -1)           # [..., 4, 2] edge normals
  a, b = np.broadcast_arrays(a, b)
  ax = np.concatenate([axes(a), axes(b)], -2)               # [..., 8, 2]
  pa = np.einsum('...kd,...jd->...kj', ax, a)               # [..., 8, 4]
  pb = np.einsum('...kd,...jd->...kj', ax, b)
  sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
  return ~np.any(sep, -1)
