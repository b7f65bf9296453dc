"""Vehicle geometry shared by the data checks (numpy), the metrics and the planner (jax.numpy):
oriented boxes (pass the array module as `xp`; one separating-axis test for the whole project),
DIPP's circle decomposition and vectors seen from a heading."""
import jax.numpy as jnp
import numpy as np


def rotate_into(xy, heading, xp=jnp):
  """Vectors xy [..., 2] expressed in the frame of heading [...] (rad, broadcast): x along the
  heading, y to its left (a rotation by -heading; rotate_into(., -h) undoes rotate_into(., h))."""
  c, s = xp.cos(heading), xp.sin(heading)
  return xp.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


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


def circle_offsets(size):
  """DIPP's circle decomposition along a vehicle's axis: offsets [..., 5] of the centres from
  the vehicle's centre (m, along its heading) and which are used [..., 5]: L < 4 -> 2 centres
  at +-(L - W)/2; 4 <= L < 8 -> 3 (centre too); L >= 8 -> 5 (also +-(L - W)/4). size [..., 2]
  (length, width). The used centres are evenly spaced."""
  length, width = size[..., 0], size[..., 1]
  off = (length - width)[..., None] * jnp.array([0.0, 0.5, -0.5, 0.25, -0.25])  # [..., 5]
  always = jnp.ones_like(length, bool)
  return off, jnp.stack([length >= 4, always, always, length >= 8, length >= 8], -1)


def circle_centers(traj, size):
  """DIPP's circle decomposition (`circle_offsets`): up to 5 centres along the heading,
  [..., T, 5, 2] and a mask [..., 5]. traj [..., T, >=3] (x, y, heading), size [..., 2]
  (length, width). Circles of radius W / sqrt(3.8) at these centres cover the box (DIPP's
  collision test)."""
  off, use = circle_offsets(size)
  h = traj[..., 2:3]
  c = traj[..., None, :2] + off[..., None, :, None] * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
  return c, use
