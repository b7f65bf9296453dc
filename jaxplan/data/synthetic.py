"""The embedded default data source: seeded, procedural, multimodal driving scenes.

`generate_scene(seed)` draws a layout (4-way junction, T-junction, straight multi-lane road or
on-ramp merge), spawns vehicles and pedestrians, and runs `traffic.Simulator` (IDM car following,
random route choice at junctions, random gap acceptance at conflicts and crosswalks, lane
changes). The EV is a cautious vehicle that, on junction layouts, approaches the junction.
`generate_scene(seed, future_seed=k)` keeps the past (up to `current_index`) and re-draws the
future: the basis of the multimodality check.

CLI: python -m jaxplan.data.synthetic --num 1000 --seed 0 --out DIR [--duration 9.1]
writes DIR/scene_<seed>.npz in the format of `jaxplan.data.scene_io`; with `--family NAME --p P`
the scenes of a risk family instead (`jaxplan.data.risk`: a minority future, of probability P,
is dangerous), as DIR/<family>_p<P>_<seed>.npz.
"""
import argparse
import hashlib
import multiprocessing as mp
import os

import numpy as np
from tqdm import tqdm

from jaxplan.data import risk
from jaxplan.data.layouts import LAYOUTS
from jaxplan.data.scene_io import save_scene
from jaxplan.data.traffic import Network, Pedestrian, Simulator, Vehicle
from jaxplan.scene import Scene

# the modules whose code decides what a cached synthetic sample holds (source_digest)
GENERATOR_FILES = ('synthetic.py', 'traffic.py', 'layouts.py', 'risk.py', 'features.py',
                   'route.py', 'lane_graph.py')


def source_digest() -> str:
  """sha1 of GENERATOR_FILES' code: part of every synthetic cache key (training pools,
  true re-draws), so a change to the generator or the features never reuses stale samples."""
  here = os.path.dirname(os.path.abspath(__file__))
  src = hashlib.sha1()
  for name in GENERATOR_FILES:
    with open(os.path.join(here, name), 'rb') as f:
      src.update(f.read())
  return src.hexdigest()

DEFAULT_LAYOUT_WEIGHTS = {'junction4': 0.4, 'tjunction': 0.25, 'straight': 0.2, 'merge': 0.15}


# Each vehicle's hidden driver parameters, uniform on these ranges (drawn once per scene; the
# past shows them only through its motion): desired speed / limit, IDM time headway (s), maximum
# and comfortable accelerations (m/s^2), accepted time gap at conflicts (s)
DRIVER_PRIOR = {'v_factor': (0.85, 1.1), 'headway': (1.0, 1.8), 'a_max': (1.2, 2.0),
                'b_comf': (1.8, 2.6), 'gap_accept': (1.5, 5.0)}


def _spawn_vehicles(rng, layout, net):
  vehicles = []
  for lid in layout.entries:
    lane = net.lanes[lid]
    length = net.cum[lid][-1]
    if layout.name in ('straight', 'merge') and length > 150:
      lo, hi = length / 2 - 90, length / 2 + 40
    else:
      lo, hi = 2.0, length - 6.0
    s = hi - rng.uniform(0, 15)
    while s > lo:
      if rng.random() < 0.7:
        veh_len, veh_w = rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1)
        v_factor = rng.uniform(*DRIVER_PRIOR['v_factor'])
        v = lane.speed_limit * v_factor * rng.uniform(0.4, 0.9)
        vehicles.append(Vehicle(path=[lid], offsets=[0.0, length], s=float(s), v=float(v),
                                length=veh_len, width=veh_w, v_factor=v_factor,
                                headway=rng.uniform(*DRIVER_PRIOR['headway']),
                                a_max=rng.uniform(*DRIVER_PRIOR['a_max']),
                                b_comf=rng.uniform(*DRIVER_PRIOR['b_comf']),
                                gap_accept=rng.uniform(*DRIVER_PRIOR['gap_accept'])))
      s -= rng.uniform(14.0, 35.0)
  return vehicles


def _spawn_pedestrians(rng, layout):
  peds = []
  for c, poly in enumerate(layout.crosswalks):
    if rng.random() > 0.6:
      continue
    a = 0.5 * (poly[0] + poly[1])
    b = 0.5 * (poly[2] + poly[3])
    d = (b - a) / np.linalg.norm(b - a)
    along = (poly[1] - poly[0]) / np.linalg.norm(poly[1] - poly[0])
    for k in range(int(rng.integers(1, 3))):
      start, end = (a - 0.5 * d, b + 0.5 * d) if rng.random() < 0.5 else (b + 0.5 * d, a - 0.5 * d)
      jitter = (-0.6 if k == 0 else 0.6) * along
      peds.append(Pedestrian(start=start + jitter, end=end + jitter, crosswalk=c,
                             speed=rng.uniform(1.1, 1.6), hazard=rng.uniform(0.01, 0.08),
                             gap_accept=rng.uniform(2.5, 6.0)))
  return peds


def _choose_ev(rng, layout, net, vehicles):
  """Index of the EV: on junctions a vehicle 20-50 m before the junction, else near x = -30."""
  cands = []
  for i, v in enumerate(vehicles):
    lane_len = net.cum[v.path[0]][-1]
    if layout.junction and layout.name != 'merge':
      ok = 20.0 < lane_len - v.s < 50.0
    else:
      ok = abs(v.s - lane_len / 2 + 30) < 25
    if ok:
      cands.append(i)
  if not cands:
    return None
  return int(cands[int(rng.integers(len(cands)))])


def generate_scene(seed: int, *, layout: str = None, duration: float = 9.1, dt: float = 0.1,
                   current_index: int = 19, warmup: float = 2.0, future_seed: int = None,
                   layout_weights=None, redraw_routes: bool = False,
                   redraw_drivers: bool = False, hidden=()) -> Scene:
  """One synthetic Scene (world frame).

  Args:
    seed: draws the layout, the agents and every random decision of the past.
    layout: one of LAYOUTS, or None to draw one with `layout_weights`.
    duration: seconds recorded (9.1 like WOMD's standard scenes, 20 like training_20s).
    current_index: step of "now"; decisions after it use `future_seed`'s stream.
    warmup: seconds simulated before recording starts (so histories are already consistent).
    future_seed: None to continue the past's stream, or an int to re-draw the future.
    redraw_routes: with future_seed, also re-draw the junction choices made before now for
      lanes a vehicle has not entered yet (the simulator draws them 20 m ahead; the past barely
      shows them). Without it the re-draws share those hidden choices with the log, and their
      spread is the future's given the past *and* the routes (traffic.Simulator).
    redraw_drivers: with future_seed, also draw every other vehicle's hidden driver parameters
      (DRIVER_PRIOR) again at now, from the prior: the re-draws then no longer share the log's
      driver types, which the past only partly reveals. The prior ignores what the past does
      reveal (a steady cruiser's desired speed), so these draws are wider than the future given
      the past: an upper bound on its spread, where redraw_routes alone is a lower one.
    hidden: track indices taken out of the simulation at now (a diagnostic): after now nobody
      sees them and they are invalid, so the others' futures are those without them.
  """
  if (redraw_routes or redraw_drivers) and future_seed is None:
    raise ValueError('synthetic: redraw_routes / redraw_drivers need a future_seed (the log '
                     'keeps its routes and drivers)')
  if layout is not None and layout not in LAYOUTS:
    raise ValueError(f'synthetic: unknown layout {layout!r}; known: {sorted(LAYOUTS)}')
  if not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f'synthetic: seed must be an integer >= 0, got {seed!r}')
  if not duration > (current_index + 1) * dt:
    raise ValueError(f'synthetic: duration must be > (current_index + 1) * dt = '
                     f'{(current_index + 1) * dt:.1f} s, got {duration}')
  rng = np.random.default_rng([seed, 0])
  weights = layout_weights or DEFAULT_LAYOUT_WEIGHTS
  for attempt in range(20):
    name = layout or rng.choice(list(weights), p=np.array(list(weights.values())) / sum(weights.values()))
    lay = LAYOUTS[name](rng)
    net = Network.create(lay)
    vehicles = _spawn_vehicles(rng, lay, net)
    ev = _choose_ev(rng, lay, net, vehicles)
    if ev is not None:
      break
  else:
    raise RuntimeError(f'synthetic: seed {seed}: no EV candidate after 20 layouts')
  e = vehicles[ev]
  e.is_ev, e.gap_accept, e.headway, e.a_max, e.b_comf, e.v_factor = True, 5.0, 1.6, 1.5, 2.2, 0.95
  vehicles = [e] + vehicles[:ev] + vehicles[ev + 1:]          # EV first
  peds = _spawn_pedestrians(rng, lay)
  n_warm = int(round(warmup / dt))
  n_steps = int(round(duration / dt))
  rng_past = np.random.default_rng([seed, 1])
  rng_future = rng_past if future_seed is None else np.random.default_rng([seed, 2, future_seed])
  sim = Simulator(net, vehicles, peds, dt, rng_past, rng_future,
                  switch_step=n_warm + current_index - 1, redraw_routes=redraw_routes,
                  driver_prior=DRIVER_PRIOR if redraw_drivers else None, hidden=hidden)
  tracks = sim.run(n_warm, n_steps)                           # [A, S, 10]
  return Scene.build(tracks=tracks, track_ids=np.arange(tracks.shape[0]), sdc_index=0, dt=dt,
                     current_index=current_index, lanes=lay.lanes, crosswalks=lay.crosswalks,
                     scenario_id=f'synthetic-{lay.name}-{seed}')


def pool_choice(seed: int, risk_share: float = 0.0, risk_ps=(0.1, 0.3, 0.5),
                risk_families=risk.FAMILIES):
  """What scene `seed` of a training pool is (`pool_scene`): None for the default traffic, or
  (family, p) of a risk scene. Drawn from the seed's own stream ([seed, 6], which no generator
  uses): with probability `risk_share` a risk scene, its family and p uniform over
  `risk_families` and `risk_ps`."""
  if not 0.0 <= risk_share <= 1.0:
    raise ValueError(f'synthetic: risk_share must be in [0, 1], got {risk_share}')
  if risk_share == 0.0:
    return None
  if not risk_ps or not risk_families:
    raise ValueError('synthetic: risk_share > 0 needs risk_ps and risk_families (non-empty), '
                     f'got {risk_ps!r} and {risk_families!r}')
  rng = np.random.default_rng([seed, 6])
  if rng.random() >= risk_share:
    return None
  return (str(risk_families[rng.integers(len(risk_families))]),
          float(risk_ps[rng.integers(len(risk_ps))]))


def pool_scene(seed: int, risk_share: float = 0.0, risk_ps=(0.1, 0.3, 0.5),
               risk_families=risk.FAMILIES) -> Scene:
  """Scene `seed` of a training pool that mixes the risk families (`jaxplan.data.risk`) in:
  `generate_scene(seed)`, or the risk scene `pool_choice` draws (risk_share 0: always the
  former). The risk scenes' windows at "now" teach the predictor futures the default traffic
  never has (hard braking, a pedestrian stepping out, a cut-in, a crossing vehicle that goes),
  each with its minority probability p: what planning against M samples with CVaR needs."""
  choice = pool_choice(seed, risk_share, risk_ps, risk_families)
  if choice is None:
    return generate_scene(seed)
  return risk.generate_risk_scene(choice[0], seed, choice[1])


def _write(args):
  seed, out, duration, family, p = args
  if family is None:
    path = os.path.join(out, f'scene_{seed:07d}.npz')
    make = lambda: generate_scene(seed, duration=duration)
  else:
    path = os.path.join(out, f'{family}_p{p:g}_{seed:07d}.npz')
    make = lambda: risk.generate_risk_scene(family, seed, p, duration=duration)
  if not os.path.exists(path):
    save_scene(path, make())
  return path


def main(argv=None):
  ap = argparse.ArgumentParser(description='Generate synthetic scenes as .npz files.')
  ap.add_argument('--num', type=int, default=100)
  ap.add_argument('--seed', type=int, default=0, help='first seed; scene i uses seed + i')
  ap.add_argument('--out', required=True)
  ap.add_argument('--duration', type=float, default=9.1)
  ap.add_argument('--workers', type=int, default=os.cpu_count() or 1)
  ap.add_argument('--family', choices=risk.FAMILIES, default=None,
                  help='a risk family (jaxplan.data.risk) instead of the default scenes')
  ap.add_argument('--p', type=float, default=0.3,
                  help="with --family: probability of the risk agent's dangerous mode")
  args = ap.parse_args(argv)
  if not 0.0 <= args.p <= 1.0:
    ap.error(f'--p must be in [0, 1], got {args.p}')
  if args.seed < 0:
    ap.error(f'--seed must be >= 0, got {args.seed}')
  if args.num < 1:
    ap.error(f'--num must be >= 1, got {args.num}')
  if not args.duration > 2.0:
    ap.error(f'--duration must be > 2.0 s (20 steps of history), got {args.duration}')
  os.makedirs(args.out, exist_ok=True)
  jobs = [(args.seed + i, args.out, args.duration, args.family, args.p) for i in range(args.num)]
  if args.workers <= 1:
    for job in tqdm(jobs, desc='scenes', unit='scene'):
      _write(job)
  else:
    with mp.get_context('spawn').Pool(args.workers) as pool:
      for _ in tqdm(pool.imap_unordered(_write, jobs, chunksize=4), total=len(jobs),
                    desc='scenes', unit='scene'):
        pass
  print(f'wrote {len(jobs)} scenes to {args.out}')


if __name__ == '__main__':
  main()
