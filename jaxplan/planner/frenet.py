"""Projection of points onto a route polyline: arc length s and signed lateral offset l.

The route is a polyline [R, 3] (x, y, heading) at any spacing, with no assumption about where the
EV sits on it (DIPP assumed index 200). The nearest segment is chosen without gradient; the
projection onto that segment is differentiable. Past the first and last points the end segments
are extended, so s keeps growing beyond the route's ends.
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplan.planner.indexing import argmin_first


class Projection(NamedTuple):
  """Per-point projection results, all shaped like the points' leading dims [...]."""
  s: jax.Array        # arc length along the route (m), 0 at route[0]
  l: jax.Array        # signed lateral offset (m), positive to the left of the route direction
  foot: jax.Array     # [..., 2] the projected point on the route
  heading: jax.Array  # route heading at the foot (rad), interpolated along the segment


def _nearest_segment(pts, a, seg, seg_len2, coarse):
  """Index [P] of the nearest segment to each point, without gradient.

  With coarse > 1 the search is two-level: the nearest of every coarse-th route point, then the
  nearest segment within +-coarse segments of it. Exact unless the route passes within
  coarse * spacing of itself; reductions over [P, R] are slow on XLA's CPU backend, and this one
  touches about R / coarse + 2 coarse candidates per point instead of R.
  """
  n_seg = seg.shape[0]
  pts = jax.lax.stop_gradient(pts)
  if coarse > 1 and n_seg > 4 * coarse:
    anchors = a[::coarse]                                            # [R / c, 2]
    j = argmin_first(jnp.sum((pts[:, None] - anchors[None]) ** 2, -1)) * coarse
    cand = jnp.clip(j[:, None] + jnp.arange(-coarse, coarse + 1)[None], 0, n_seg - 1)
  else:
    cand = jnp.broadcast_to(jnp.arange(n_seg)[None], (pts.shape[0], n_seg))
  pa = pts[:, None, :] - a[cand]                                     # [P, C, 2]
  sg = seg[cand]
  t = jnp.clip(jnp.sum(pa * sg, -1) / seg_len2[cand], 0.0, 1.0)
  d2 = jnp.sum((pa - t[..., None] * sg) ** 2, -1)
  best = argmin_first(d2)
  return jnp.take_along_axis(cand, best[:, None], -1)[:, 0]


def project(points, route, coarse: int = 8):
  """Projects points [..., 2] onto route [R, 3]; returns a `Projection`.

  coarse: stride of the two-level nearest-segment search (1 = exhaustive); see
  `_nearest_segment`.
  """
  lead = points.shape[:-1]
  pts = points.reshape(-1, 2)
  a = route[:-1, :2]
  seg = route[1:, :2] - a                                          # [R-1, 2]
  seg_len2 = jnp.maximum(jnp.sum(seg * seg, -1), 1e-12)
  seg_len = jnp.sqrt(seg_len2)
  cum = jnp.concatenate([jnp.zeros((1,), route.dtype), jnp.cumsum(seg_len)])

  idx = jax.lax.stop_gradient(_nearest_segment(pts, a, seg, seg_len2, coarse))   # [P]

  n_seg = seg.shape[0]
  a_i, seg_i, len2_i, len_i = a[idx], seg[idx], seg_len2[idx], seg_len[idx]
  rel = pts - a_i
  t = jnp.sum(rel * seg_i, -1) / len2_i
  lo = jnp.where(idx == 0, -jnp.inf, 0.0)
  hi = jnp.where(idx == n_seg - 1, jnp.inf, 1.0)
  t = jnp.clip(t, lo, hi)
  foot = a_i + t[:, None] * seg_i
  s = cum[idx] + t * len_i
  l = (seg_i[:, 0] * rel[:, 1] - seg_i[:, 1] * rel[:, 0]) / len_i
  h0, h1 = route[idx, 2], route[idx + 1, 2]
  dh = jnp.arctan2(jnp.sin(h1 - h0), jnp.cos(h1 - h0))
  heading = h0 + jnp.clip(t, 0.0, 1.0) * dh
  return Projection(s.reshape(lead), l.reshape(lead), foot.reshape(lead + (2,)),
                    heading.reshape(lead))
