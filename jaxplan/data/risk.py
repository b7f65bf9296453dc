"""The risk suite: synthetic scene families where a minority future is dangerous, with its
probability p as a parameter and the ground truth known.

Each family puts one *risk agent* near the EV; after the scene's "now" (`current_index`) the risk
agent takes its dangerous mode with probability p, else its safe one:

- `crossing`: a 4-way junction, the EV drives straight across; a vehicle on the crossing arm at
  constant speed, timed to reach the crossing within 0.2 s of the EV (at both speeds "now"),
  keeps going (ignores the EV) or yields (holds 5 m before the conflict zone until the EV has
  left it, then drives on).
- `lead_brake`: a straight road, a lead vehicle 12-25 m ahead in the EV's lane at the EV's
  speed brakes hard (5-7 m/s^2, to a stop) from a random moment in the first 1.5 s, or drives
  on.
- `pedestrian`: a straight road, a pedestrian waiting at the near kerb of a crosswalk 28-40 m
  ahead steps onto it (1.2-1.6 m/s) within the first 1 s, or keeps waiting.
- `cut_in`: a straight road, a vehicle in the lane left of the EV, 10-16 m ahead at 60-75 % of
  its speed, changes into the EV's lane (over 2.5 s) from a random moment in the first 1.5 s,
  or stays.

Everything else (the EV and the other agents: IDM, the simulator's gap acceptance, crosswalk
stops) is `traffic.Simulator`, so the logged EV reacts to whatever mode was drawn. The mode and
its timing come from their own random stream, drawn only after "now": `future_seed` re-draws the
future (mode included) and keeps the past bit for bit, like `synthetic.generate_scene`. The mode
of a draw is `dangerous_mode(family, seed, p, future_seed)`: an independent Bernoulli(p) per
future seed (the same stream for every family: common random numbers across families).
`constant_velocity_hits(scene)` says whether an EV keeping its speed would hit the risk agent
(the scene's last track).

CLI: python -m jaxplan.data.synthetic --family NAME --p P --num N --out DIR
"""
import copy
import dataclasses

import numpy as np

from jaxplan.data import layouts
from jaxplan.data.traffic import Network, Pedestrian, Simulator, Vehicle
from jaxplan.geometry import box_corners, boxes_overlap
from jaxplan.scene import HEADING, LENGTH, VX, VY, WIDTH, X, Y, Scene

FAMILIES = ('crossing', 'lead_brake', 'pedestrian', 'cut_in')
CUT_IN_DURATION = 2.5       # s: the cut-in's lane change (the simulator's own take 4 s)


@dataclasses.dataclass
class Script:
  """What the risk agent does after "now": `dangerous` (the drawn mode), from `start` steps
  after now, with `strength` (braking m/s^2 for lead_brake, walking speed m/s for pedestrian)."""
  family: str
  dangerous: bool
  start: int
  strength: float


def _mode_rng(seed: int, future_seed):
  """The mode's own stream: the log (future_seed None) and every re-draw draw it independently."""
  return np.random.default_rng([seed, 4] if future_seed is None else [seed, 5, future_seed])


def draw_script(family: str, seed: int, p: float, future_seed=None) -> Script:
  """The risk agent's mode and timing for one draw of the future."""
  rng = _mode_rng(seed, future_seed)
  dangerous = bool(rng.random() < p)
  start = int(rng.integers(0, 11 if family == 'pedestrian' else 16))   # 0-1 / 0-1.5 s after now
  strength = float(rng.uniform(5.0, 7.0) if family == 'lead_brake' else rng.uniform(1.2, 1.6))
  return Script(family, dangerous, start, strength)


def dangerous_mode(family: str, seed: int, p: float, future_seed=None) -> bool:
  """The ground truth: does this draw of the future take the dangerous mode?"""
  return draw_script(family, seed, p, future_seed).dangerous


def _vehicle(lanes, net, s, v, rng, **kw):
  """A vehicle on the fixed path `lanes` (no route draws: the family fixes the route)."""
  offsets = [0.0]
  for lid in lanes:
    offsets.append(offsets[-1] + net.cum[lid][-1])
  args = dict(length=rng.uniform(4.4, 5.0), width=rng.uniform(1.8, 2.0), v_factor=1.0,
              headway=rng.uniform(1.2, 1.6), a_max=rng.uniform(1.5, 2.0),
              b_comf=rng.uniform(2.0, 2.6), gap_accept=rng.uniform(2.0, 4.0))
  args.update(kw)
  return Vehicle(path=list(lanes), offsets=offsets, s=float(s), v=float(v), **args)


def _ev(lanes, net, s, v, rng):
  return _vehicle(lanes, net, s, v, rng, is_ev=True, gap_accept=5.0, headway=1.6, a_max=1.5,
                  b_comf=2.2, v_factor=0.95)


def _lane_ids(lay, y_sign, heading_x):
  """Straight-road lanes of one direction, ordered from the centre line outwards."""
  out = [l for l in lay.lanes if np.sign(l.polyline[0, 1]) == y_sign
         and np.sign(l.polyline[-1, 0] - l.polyline[0, 0]) == heading_x]
  return [l.id for l in sorted(out, key=lambda l: abs(l.polyline[0, 1]))]


def _straight_connector(lay, incoming, outgoing_arm_heading):
  """The connector from `incoming` whose end heads along `outgoing_arm_heading` [2]."""
  lanes = {l.id: l for l in lay.lanes}
  for c in lanes[incoming].successors:
    pl = lanes[c].polyline
    d = pl[-1] - pl[-2]
    if np.dot(d / np.linalg.norm(d), outgoing_arm_heading) > 0.99:
      return c, lanes[c].successors[0]
  raise RuntimeError('risk: no straight connector (layout changed?)')


def _build(family, rng, seed, warm_now, dt):
  """(layout, network, vehicles, pedestrians, index of the risk agent: a vehicle index, or
  -1 - pedestrian index). warm_now: seconds from the start of the simulation (warm-up included)
  to now."""
  if family == 'crossing':
    lay = layouts.junction(rng, lanes_per_dir=1)
    net = Network.create(lay)
    inc = {round(float(np.arctan2(*(l.polyline[0, ::-1])) / (np.pi / 2))) % 4: l.id
           for l in lay.lanes if not l.predecessors and np.linalg.norm(l.polyline[0]) >
           np.linalg.norm(l.polyline[-1])}
    # EV from the west arm (2) heading east; the risk agent from the south arm (3) heading north
    ev_c, ev_out = _straight_connector(lay, inc[2], np.array([1.0, 0.0]))
    ag_c, ag_out = _straight_connector(lay, inc[3], np.array([0.0, 1.0]))
    zone = [c for c in net.conflicts[ag_c] if c[0] == ev_c][0]     # (ev lane, enter, exit, ...)
    v_ev, v_ag = rng.uniform(6.0, 9.0), rng.uniform(6.0, 8.5)
    t_meet = rng.uniform(2.5, 3.5)          # s after now at which the EV reaches the crossing
    ev_cross = net.cum[inc[2]][-1] + 0.5 * (zone[3] + zone[4])   # path arc length of the crossing
    ag_cross = net.cum[inc[3]][-1] + 0.5 * (zone[1] + zone[2])
    ev = _ev([inc[2], ev_c, ev_out], net, ev_cross - v_ev * (t_meet + warm_now), v_ev, rng)
    jitter = rng.uniform(-0.2, 0.2)
    agent = _vehicle([inc[3], ag_c, ag_out], net, ag_cross - v_ag * (t_meet + warm_now), v_ag, rng)
    # The cautious EV may already yield to the agent in the past, which changes when it would
    # reach the crossing: place the agent so that, at the speeds both have now, it reaches the
    # crossing within 0.2 s of the EV (a fixed point of the past: a few passes)
    for _ in range(6):
      sim = _RiskSimulator(net, copy.deepcopy([ev, agent]), [], dt, np.random.default_rng(
          [seed, 1]), None, switch_step=10 ** 9, risk_index=1,
          script=Script(family, False, 0, 0.0), now=10 ** 9)
      for _ in range(int(round(warm_now / dt))):
        sim.step()
      e_now, a_now = sim.veh
      t_ev = (ev_cross - e_now.s) / max(e_now.v, 0.5)
      moved = (ag_cross - v_ag * (t_ev + jitter)) - a_now.s
      agent.s += moved
      if abs(moved) < 0.01:
        break
    return lay, net, [ev, agent], [], 1
  lay = layouts.straight_road(rng, lanes_per_dir=2)
  net = Network.create(lay)
  east = _lane_ids(lay, -1, 1)                                      # [inner (left), outer]
  ev_lane = east[1]                                                 # the outer (right) lane
  length = net.cum[ev_lane][-1]
  v_ev = rng.uniform(8.0, 11.0)
  s_now = length / 2 - 40.0                                         # EV at x ~ -40 m now
  ev = _ev([ev_lane], net, s_now - v_ev * warm_now, v_ev, rng)
  ev.v_factor = v_ev / net.lanes[ev_lane].speed_limit            # cruises at v_ev
  if family == 'lead_brake':
    gap = rng.uniform(12.0, 25.0)
    agent = _vehicle([ev_lane], net, s_now + gap - v_ev * warm_now, v_ev, rng,
                     v_factor=v_ev / net.lanes[ev_lane].speed_limit)
    return lay, net, [ev, agent], [], 1
  if family == 'cut_in':
    v_ag = v_ev * rng.uniform(0.6, 0.75)
    ahead = rng.uniform(10.0, 16.0)
    agent = _vehicle([east[0]], net, s_now + ahead - v_ag * warm_now, v_ag, rng,
                     v_factor=v_ag / net.lanes[east[0]].speed_limit)
    return lay, net, [ev, agent], [], 1
  if family == 'pedestrian':
    x_cw = float(rng.uniform(-12.0, 0.0))                           # 28-40 m ahead of the EV now
    half_w = 2 * layouts.LANE_WIDTH + 1.0
    cw = layouts._rect(np.array([x_cw, 0.0]), np.array([1.0, 0]), np.array([0, 1.0]), 1.5, half_w)
    lay = dataclasses.replace(lay, crosswalks=[cw])
    net = Network.create(lay)
    ped = Pedestrian(start=np.array([x_cw, -half_w + 0.2]), end=np.array([x_cw, half_w - 0.2]),
                     crosswalk=0, speed=1.4, hazard=0.0, gap_accept=0.0)
    return lay, net, [ev], [ped], -1
  raise ValueError(f'risk: unknown family {family!r}; known: {FAMILIES}')


class _RiskSimulator(Simulator):
  """The simulator with one scripted risk agent after `now` (a step index)."""

  def __init__(self, *args, risk_index, script, now, **kw):
    super().__init__(*args, **kw)
    self.risk_index, self.script, self.now = risk_index, script, now

  def _after(self):
    return self.step_index - self.now - self.script.start

  def _accel(self, i, veh, poses, ped_xy):
    if i != self.risk_index:
      return super()._accel(i, veh, poses, ped_xy)
    fam, after = self.script.family, self._after()
    if fam == 'lead_brake' and self.script.dangerous and after >= 0:
      return -self.script.strength if veh.v > 0 else 0.0
    if fam == 'crossing':
      # constant speed, except that after now the safe mode holds 5 m before the conflict
      # zone until the EV has left it, then drives on (closer to the zone, the EV would read
      # the waiting agent as about to enter, and wait too)
      ev = self.veh[0]
      if self.step_index >= self.now and not self.script.dangerous:
        zone = [c for c in self.net.conflicts[veh.path[1]] if c[0] == ev.path[1]][0]
        enter = veh.offsets[1] + zone[1]
        ev_exit = ev.offsets[1] + zone[4]
        if ev.s - 0.5 * ev.length < ev_exit + 2.0 and veh.s + 0.5 * veh.length < enter:
          gap = max(enter - (veh.s + 0.5 * veh.length) - 5.0, 0.1)
          return float(-min(veh.v ** 2 / (2 * gap), 7.5)) if veh.v > 0 else 0.0
        return float(veh.a_max * (1.0 - (veh.v / self._desired_speed(veh)) ** 4))   # on again
      return 0.0
    return super()._accel(i, veh, poses, ped_xy)

  def _obstacles(self, i, veh, poses, ped_xy):
    """The EV reads a cut-in from its start (the indicator), not once the car is in its lane."""
    out = super()._obstacles(i, veh, poses, ped_xy)
    if i == 0 and self.risk_index > 0:
      other = self.veh[self.risk_index]
      if other.lc_target and other.lc_target == veh.path[0]:
        out.append((other.s - veh.s - 0.5 * (veh.length + other.length), other.v))
    return out

  def _lane_change(self, veh, poses):
    if self.risk_index < 0 or veh is not self.veh[self.risk_index] or veh.lc_target:
      return super()._lane_change(veh, poses)            # a cut-in in progress: the simulator's
    if self.script.family == 'cut_in' and self.script.dangerous and self._after() == 0:
      veh.lc_target, veh.lc_sign, veh.lc_t = self.net.lanes[veh.path[0]].right[0], -1.0, 0.0
      veh.lc_duration = CUT_IN_DURATION
    # otherwise the risk agent keeps its lane (no random lane changes)

  def _ped_step(self, p, poses):
    if self.risk_index >= 0 or p is not self.ped[-1 - self.risk_index]:
      return super()._ped_step(p, poses)
    if p.state == 0 and self.script.dangerous and self._after() >= 0:
      p.state, p.speed = 1, self.script.strength
    if p.state == 1:
      p.v = min(p.v + 1.5 * self.dt, p.speed)
      p.s += p.v * self.dt
      if p.s >= p.length:
        p.state, p.v = 2, 0.0


def constant_velocity_hits(scene: Scene) -> bool:
  """The ground truth's danger: does an EV that keeps its speed and heading from "now" overlap
  the risk agent (the scene's last track) at some future step? (oriented boxes)"""
  tr, now = scene.tracks, scene.current_index
  ev, ag = tr[0], tr[-1]
  t = (np.arange(tr.shape[1]) - now)[now + 1:] * scene.dt
  x = ev[now, X] + t * ev[now, VX]
  y = ev[now, Y] + t * ev[now, VY]
  c_ev = box_corners(x, y, np.full_like(x, ev[now, HEADING]), np.full_like(x, ev[now, LENGTH]),
                     np.full_like(x, ev[now, WIDTH]))
  fut = ag[now + 1:]
  c_ag = box_corners(fut[:, X], fut[:, Y], fut[:, HEADING], fut[:, LENGTH], fut[:, WIDTH])
  return bool(np.any(boxes_overlap(c_ev, c_ag) & scene.valid[-1, now + 1:]))


def generate_risk_scene(family: str, seed: int, p: float, *, future_seed: int = None,
                        duration: float = 9.1, dt: float = 0.1, current_index: int = 19,
                        warmup: float = 2.0) -> Scene:
  """One scene of a risk family (world frame), the risk agent's mode drawn with probability p.

  Args:
    family: one of FAMILIES.
    seed: draws the layout, the agents and every decision of the past.
    p: probability of the dangerous mode, in [0, 1].
    future_seed: None for the log, or an int to re-draw the future (mode included).
    duration, dt, current_index, warmup: as in `synthetic.generate_scene`.
  """
  if family not in FAMILIES:
    raise ValueError(f'risk: unknown family {family!r}; known: {FAMILIES}')
  if not 0.0 <= p <= 1.0:
    raise ValueError(f'risk: p must be in [0, 1], got {p}')
  if not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f'risk: seed must be an integer >= 0, got {seed!r}')
  rng = np.random.default_rng([seed, 3])
  n_warm = int(round(warmup / dt))
  lay, net, vehicles, peds, risk_index = _build(family, rng, seed, warmup + current_index * dt, dt)
  rng_past = np.random.default_rng([seed, 1])
  rng_future = rng_past if future_seed is None else np.random.default_rng([seed, 2, future_seed])
  now = n_warm + current_index
  sim = _RiskSimulator(net, vehicles, peds, dt, rng_past, rng_future,
                       switch_step=now - 1, risk_index=risk_index,
                       script=draw_script(family, seed, p, future_seed), now=now)
  tracks = sim.run(n_warm, int(round(duration / dt)))          # [A, S, 10]
  return Scene.build(tracks=tracks, track_ids=np.arange(tracks.shape[0]), sdc_index=0, dt=dt,
                     current_index=current_index, lanes=lay.lanes, crosswalks=lay.crosswalks,
                     scenario_id=f'risk-{family}-p{p:g}-{seed}')
