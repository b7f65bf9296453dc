"""Independent numpy implementations (loops, brute force) used as references in planner tests."""
import math

import numpy as np


def rollout(state0, u, dt=0.1, wb=3.089, amax=5.0, dmax=0.5, eps=0.05):
  x, y, th, w = [float(s) for s in state0]
  out = []
  for a_raw, d_raw in np.asarray(u, np.float64):
    a = amax * math.tanh(a_raw / amax)
    d = dmax * math.tanh(d_raw / dmax)
    w = w + a * dt                                 # integrated speed; forward speed below
    v = w if w >= 0 else w / (1 - w / eps)
    th = th + v * math.tan(d) / wb * dt
    x = x + v * math.cos(th) * dt
    y = y + v * math.sin(th) * dt
    out.append((x, y, th, v))
  return np.array(out)


def project(p, route):
  """Brute force over all segments (numpy); extends the end segments. Returns (s, l, heading)."""
  a, b = route[:-1, :2], route[1:, :2]
  seg = b - a
  ln = np.hypot(seg[:, 0], seg[:, 1])
  t = np.sum((p - a) * seg, 1) / ln ** 2
  tc = np.clip(t, 0.0, 1.0)
  d = np.hypot(*(p - (a + tc[:, None] * seg)).T)
  i = int(np.argmin(d))
  n = len(seg)
  te = t[i] if (i == 0 and t[i] < 0) or (i == n - 1 and t[i] > 1) else tc[i]
  cum = np.r_[0.0, np.cumsum(ln)]
  l = (seg[i, 0] * (p[1] - a[i, 1]) - seg[i, 1] * (p[0] - a[i, 0])) / ln[i]
  dh = math.atan2(math.sin(route[i + 1, 2] - route[i, 2]), math.cos(route[i + 1, 2] - route[i, 2]))
  return cum[i] + te * ln[i], l, route[i, 2] + tc[i] * dh


def wrap(a):
  return math.atan2(math.sin(a), math.cos(a))


def safety_gaps(ev_xy, ev_s, ev_l, agents_xy, agents_s, agents_l, valid, sample_valid,
                ev_size, agents_size, lat_margin, margin):
  """ev_* [K], agents_* [M, N, K] -> gaps [K, M]."""
  k_len = len(ev_s)
  m_len, n_len = agents_s.shape[:2]
  gaps = np.zeros((k_len, m_len))
  for k in range(k_len):
    for m in range(m_len):
      if not sample_valid[m]:
        continue
      best = None
      for n in range(n_len):
        if not valid[n]:
          continue
        ahead = agents_s[m, n, k] - ev_s[k] > 0
        corridor = abs(ev_l[k] - agents_l[m, n, k]) < 0.5 * (ev_size[1] + agents_size[n, 1]) + lat_margin
        if ahead and corridor:
          d = float(np.hypot(*(ev_xy[k] - agents_xy[m, n, k])))
          if best is None or d < best[0]:
            best = (d, n)
      if best is not None:
        eps = 0.5 * (ev_size[0] + agents_size[best[1], 0]) + margin
        gaps[k, m] = max(eps - best[0], 0.0)
  return gaps


def cvar(gaps, delta, sample_valid):
  """(1/k) sum_t sum_{i<=k} sorted gaps, k = ceil(M_valid * delta)."""
  mv = int(np.sum(sample_valid))
  k = max(1, math.ceil(mv * delta - 1e-9))
  total = 0.0
  for row in gaps:
    vals = sorted([g for g, ok in zip(row, sample_valid) if ok], reverse=True)
    total += sum(vals[:k]) / k
  return total
