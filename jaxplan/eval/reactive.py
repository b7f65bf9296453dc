"""Reactive surrounding agents for the closed loop: log replay with IDM braking for the EV.

Beyond the paper, whose closed loop replays the log. Every agent valid at the start follows its
own *logged path* (the polyline through its logged positions) and never gets ahead of its logged
position at that time; along the path its speed follows the Intelligent Driver Model (IDM) with
the simulated EV as the leader whenever the EV's box overlaps the path ahead. So an agent that
the EV does not obstruct replays its log exactly, an agent the EV blocks brakes and waits behind
it, and once the EV is out of the way the agent accelerates (IDM free road, desired speed its
largest logged speed) back toward its log. Agents react to the EV only, not to each other (their
logged interactions with each other are kept).

    agents = init_agents(scene, t0)
    agents = step_agents(agents, sim_tracks, t, ev_row, dt, IDMConfig())   # writes row t + 1
"""
import dataclasses

import numpy as np

from jaxplan.scene import HEADING, LENGTH, VALID, VX, VY, WIDTH, X, Y


@dataclasses.dataclass(frozen=True)
class IDMConfig:
  """IDM parameters (Treiber et al. 2000; the values are common urban-traffic choices)."""
  max_accel: float = 2.0          # a, m/s^2
  comfort_decel: float = 3.0      # b, m/s^2
  min_gap: float = 2.0            # s0, m (bumper to bumper, standing)
  headway: float = 1.5            # T, s
  exponent: float = 4.0           # delta
  lookahead: float = 40.0         # m along the agent's path searched for the EV
  lateral_margin: float = 0.5     # m added to the half widths when testing the EV against a path


def idm_accel(v, v0, gap, dv, cfg: IDMConfig):
  """IDM acceleration. v: own speed, v0: desired speed, gap: bumper gap to the leader (np.inf:
  none), dv: v - leader speed (closing rate). Broadcasts over arrays."""
  v = np.asarray(v, np.float64)
  free = 1.0 - (v / np.maximum(v0, 1e-3)) ** cfg.exponent
  s_star = cfg.min_gap + np.maximum(
      0.0, v * cfg.headway + v * dv / (2.0 * np.sqrt(cfg.max_accel * cfg.comfort_decel)))
  inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 1e-2)) ** 2, 0.0)
  return cfg.max_accel * (free - inter)


@dataclasses.dataclass
class PathAgent:
  """One reactive agent: its logged path and its state along it (arc length s, speed v)."""
  row: int
  path: np.ndarray           # [P + 1, 2] logged positions at `steps`, then one point ahead
  heading: np.ndarray        # [P + 1] unwrapped logged headings (the last one repeated)
  arc: np.ndarray            # [P + 1] cumulative arc length
  steps: np.ndarray          # [P] scene step of each logged path point
  v0: float                  # desired speed
  s: float
  v: float


def init_agents(scene, t0: int, cfg: 'IDMConfig' = None):
  """Reactive agents of `scene` from step t0: every non-EV agent valid at t0 (agents appearing
  later replay their log)."""
  cfg = cfg or IDMConfig()
  out = []
  for a in range(scene.tracks.shape[0]):
    tr = scene.tracks[a]
    if a == scene.sdc_index or tr[t0, VALID] < 0.5:
      continue
    steps = np.nonzero(tr[t0:, VALID] > 0.5)[0] + t0
    heading = np.unwrap(tr[steps, HEADING])
    # the logged path, extended straight ahead by the lookahead from its last point: an EV just
    # beyond where the log ends (a slow agent covers little ground) still blocks the agent
    end = tr[steps[-1], [X, Y]] + cfg.lookahead * np.array([np.cos(heading[-1]),
                                                             np.sin(heading[-1])])
    path = np.concatenate([tr[steps][:, [X, Y]], end[None]])
    heading = np.concatenate([heading, heading[-1:]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    speeds = np.hypot(tr[steps, VX], tr[steps, VY])
    out.append(PathAgent(a, path, heading, arc, steps, v0=max(float(speeds.max()), 0.5), s=0.0,
                         v=float(speeds[0])))
  return out


def _ev_gap(agent: PathAgent, row_a, ev, cfg: IDMConfig):
  """(gap, leader speed along the path) to the EV if its box overlaps the path ahead within the
  lookahead, else (inf, 0). ev: the EV's track row."""
  a, b = agent.path[:-1], agent.path[1:]
  if len(a) == 0:
    return np.inf, 0.0
  ab = b - a
  seg = np.linalg.norm(ab, axis=1)
  ok = seg > 1e-6
  u = np.clip(((ev[[X, Y]] - a) * ab).sum(1) / np.maximum(seg ** 2, 1e-12), 0.0, 1.0)
  dist = np.linalg.norm(a + u[:, None] * ab - ev[[X, Y]], axis=1)
  s_at = agent.arc[:-1] + u * seg
  near = ok & (dist < 0.5 * (row_a[WIDTH] + ev[WIDTH]) + cfg.lateral_margin)
  near &= (s_at > agent.s) & (s_at <= agent.s + cfg.lookahead)
  if not near.any():
    return np.inf, 0.0
  j = np.nonzero(near)[0][np.argmin(s_at[near])]
  gap = s_at[j] - agent.s - 0.5 * (row_a[LENGTH] + ev[LENGTH])
  tangent = ab[j] / seg[j]
  return float(gap), float(ev[[VX, VY]] @ tangent)


def step_agents(agents, tracks, t: int, ev_index: int, dt: float, cfg: IDMConfig):
  """Advances every reactive agent from step t to t + 1 against the EV at step t and writes its
  row t + 1 into `tracks` [A, S, 10] (in place; rows of non-reactive agents are untouched)."""
  ev = tracks[ev_index, t]
  for ag in agents:
    log_next = tracks[ag.row, t + 1]
    if log_next[VALID] < 0.5:                  # the log ends (or pauses): so does the agent
      continue
    s_log = float(np.interp(t + 1, ag.steps, ag.arc[:-1]))
    gap, v_lead = _ev_gap(ag, tracks[ag.row, t], ev, cfg)
    acc = float(idm_accel(ag.v, ag.v0, gap, ag.v - v_lead, cfg))
    v = max(0.0, ag.v + acc * dt)
    s = min(ag.s + v * dt, s_log)
    ag.v, ag.s = (s - ag.s) / dt, s
    if s >= s_log - 1e-9:                      # on its log: the logged state exactly
      continue
    x = np.interp(s, ag.arc, ag.path[:, 0])
    y = np.interp(s, ag.arc, ag.path[:, 1])
    h = np.interp(s, ag.arc, ag.heading)
    log_next[X], log_next[Y], log_next[HEADING] = x, y, (h + np.pi) % (2 * np.pi) - np.pi
    log_next[VX], log_next[VY] = ag.v * np.cos(h), ag.v * np.sin(h)
  return agents
