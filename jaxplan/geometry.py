"""Oriented-box geometry shared by the data checks (numpy) and the metrics (jax.numpy): pass the
array module as `xp`. One implementation of the separating-axis test for the whole project."""
import numpy as np


def box_corners(x, y, heading, length, width, xp=np):
  """Corners [..., 4, 2] of oriented boxes (all inputs broadcast)."""
  c, s = xp.cos(heading), xp.sin(heading)
  dx = xp.stack([0.5 * length * c, 0.5 * length * s], -1)
  dy = xp.stack([-0.5 * width * s, 0.5 * width * c], -1)
  ctr = xp.stack([x, y], -1)
  return xp.stack([ctr + dx + dy, ctr - dx + dy, ctr - dx - dy, ctr + dx - dy], -2)


def boxes_overlap(a, b, xp=np):
  """Separating-axis test for convex quads a, b [..., 4, 2] -> bool [...] (touching counts)."""
  def axes(p):
    e = xp.roll(p, -1, -2) - p
    return xp.stack([-e[..., 1], e[..., 0]], -1)           # [..., 4, 2] edge normals
  a, b = xp.broadcast_arrays(a, b)
  ax = xp.concatenate([axes(a), axes(b)], -2)               # [..., 8, 2]
  pa = xp.einsum('...kd,...jd->...kj', ax, a)               # [..., 8, 4]
  pb = xp.einsum('...kd,...jd->...kj', ax, b)
  sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
  return ~xp.any(sep, -1)
