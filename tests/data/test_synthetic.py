import multiprocessing as mp
import os

import numpy as np
import pytest

from jaxplan.data import sanity
from jaxplan.data.synthetic import generate_scene, main as synthetic_main
from jaxplan.scene import VALID, X, Y


@pytest.fixture(scope='module')
def scenes():
  return [generate_scene(s) for s in range(30)]


def test_same_seed_same_scene_and_layouts_vary(scenes):
  np.testing.assert_array_equal(generate_scene(7).tracks, scenes[7].tracks)
  names = {s.scenario_id.split('-')[1] for s in scenes}
  assert names == {'junction4', 'tjunction', 'straight', 'merge'}


def test_agents_never_start_overlapping(scenes):
  for s in scenes:
    assert sanity.overlaps_at(s, 0) == [], s.scenario_id


def test_trajectories_are_kinematically_plausible(scenes):
  for s in scenes:
    acc, yaw = sanity.vehicle_kinematics(s)
    assert acc < 8.0 and yaw < 1.5, (s.scenario_id, acc, yaw)
    d, between = sanity.lane_offsets(s)
    assert np.all((d < 1.5) | between), (s.scenario_id, d.max())


def _collides(seed):
  return seed if sanity.ev_collision_steps(generate_scene(seed)) else None


@pytest.mark.slow
def test_ev_log_has_no_collision_in_40_scenes():
  """40 seeds the other tests do not use (bench/data.py checks 1000: ~10 CPU-minutes)."""
  with mp.get_context('spawn').Pool(os.cpu_count() or 1) as pool:
    bad = [s for s in pool.map(_collides, range(5000, 5040), chunksize=5) if s is not None]
  assert bad == []


def test_futures_are_multimodal_and_pasts_identical():
  """6 junction scenes x 6 re-drawn futures (measured: 5 of the 6 have 2 or more endpoint
  modes, 11 of the first 12)."""
  counts = []
  for seed in range(6):
    past_same, modes = sanity.future_endpoint_modes(seed, num_futures=6,
                                                    layout='junction4' if seed % 2 else 'tjunction')
    assert past_same
    counts.append(modes)
  frac = np.mean(np.array(counts) >= 2)
  assert frac >= 0.5, counts


def test_cli_writes_scene_files(tmp_path):
  synthetic_main(['--num', '3', '--seed', '5', '--out', str(tmp_path), '--workers', '1'])
  files = sorted(os.listdir(tmp_path))
  assert files == ['scene_0000005.npz', 'scene_0000006.npz', 'scene_0000007.npz']
  from jaxplan.data.scene_io import load_scene
  back = load_scene(tmp_path / files[0])
  np.testing.assert_array_equal(back.tracks, generate_scene(5).tracks)


def test_bad_generator_arguments_are_one_line_errors(tmp_path, capsys):
  with pytest.raises(ValueError, match="unknown layout 'roundabout'; known: .*junction4"):
    generate_scene(0, layout='roundabout')
  with pytest.raises(ValueError, match='seed must be an integer >= 0'):
    generate_scene(-5)
  with pytest.raises(ValueError, match='duration must be >'):
    generate_scene(0, duration=0.0)
  for args, msg in ((['--seed', '-5'], '--seed must be >= 0'),
                    (['--duration', '0'], '--duration must be > 2.0'),
                    (['--num', '0'], '--num must be >= 1')):
    with pytest.raises(SystemExit) as e:
      synthetic_main(['--out', str(tmp_path)] + args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert msg in err and 'Traceback' not in err


def test_scalar_pose_equals_the_vectorised_path_lookup():
  """Simulator.pose (the simulator's scalar fast path) is poses_at for one arc length: inside a
  multi-lane path, at its knots, before its start and past its end (both extrapolate)."""
  from jaxplan.data.layouts import LAYOUTS
  from jaxplan.data.traffic import Network, Simulator, Vehicle
  lay = LAYOUTS['junction4'](np.random.default_rng(0))
  net = Network.create(lay)
  lid = next(l for l in lay.entries if net.lanes[l].successors)
  path, offsets = [lid], [0.0, float(net.cum[lid][-1])]
  while net.lanes[path[-1]].successors and len(path) < 3:
    nxt = net.lanes[path[-1]].successors[-1]
    path.append(nxt)
    offsets.append(offsets[-1] + float(net.cum[nxt][-1]))
  veh = Vehicle(path=path, offsets=offsets, s=0.0, v=0.0, length=4.5, width=2.0, v_factor=1.0,
                headway=1.5, a_max=1.5, b_comf=2.0, gap_accept=2.0)
  sim = Simulator(net, [veh], [], 0.1, None, None, 0)
  _, cum = sim._polyline(veh)
  s = np.concatenate([np.linspace(-5.0, offsets[-1] + 5.0, 701), cum, cum + 1e-7])
  want = sim.poses_at(veh, s)
  got = np.array([sim.pose(veh, float(x)) for x in s])
  assert len(path) >= 2 and np.ptp(want[:, 2]) > 0.5            # the path turns
  np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def _approach(redraw_routes: bool, future_seed: int, is_ev: bool = False):
  """One vehicle 25 m before a junction4 entry lane's end at 8 m/s; the switch to the future's
  stream comes after 1.5 s, when it has drawn its junction choice (20 m ahead) but not entered
  it. Returns (positions before the switch [S, 3], the successor it drove into)."""
  from jaxplan.data.layouts import LAYOUTS
  from jaxplan.data.traffic import Network, Simulator, Vehicle
  lay = LAYOUTS['junction4'](np.random.default_rng(0))
  net = Network.create(lay)
  lid = next(l for l in lay.entries if len(net.lanes[l].successors) >= 2)
  end = float(net.cum[lid][-1])
  veh = Vehicle(path=[lid], offsets=[0.0, end], s=end - 25.0, v=8.0, length=4.5, width=2.0,
                v_factor=1.0, headway=1.5, a_max=1.5, b_comf=2.0, gap_accept=2.0, is_ev=is_ev)
  sim = Simulator(net, [veh], [], 0.1, np.random.default_rng(0),
                  np.random.default_rng([1, future_seed]), switch_step=15,
                  redraw_routes=redraw_routes)
  past = []
  for _ in range(16):
    sim.step()
    past.append(sim.position(veh))
  assert len(veh.path) == 2 and veh.s < end          # drawn, not entered, at the switch
  for _ in range(30):
    sim.step()
  assert veh.s > end + 1.0                            # it did enter the junction
  return np.array(past), veh.path[1], net.lanes[lid].successors


def test_redraw_routes_draws_the_unentered_junction_choice_again():
  """Kept (the default): every future takes the turn drawn before the switch. Redrawn: the turn
  is drawn again after it (12 futures over >= 2 successors: all alike has probability <=
  2^-11), and the past is the same bits either way. The EV keeps its route."""
  runs = {(r, k): _approach(r, k) for r in (False, True) for k in range(12)}
  past0, _, successors = runs[False, 0]
  for past, _, _ in runs.values():
    np.testing.assert_array_equal(past, past0)
  kept = {runs[False, k][1] for k in range(12)}
  redrawn = {runs[True, k][1] for k in range(12)}
  assert len(kept) == 1 and redrawn <= set(successors) and len(redrawn) >= 2, (kept, redrawn)
  assert {_approach(True, k, is_ev=True)[1] for k in range(6)} == kept


def test_generator_redraw_routes_keeps_the_log_past():
  log = generate_scene(3, layout='junction4')
  t = 19
  for j in range(2):
    s = generate_scene(3, layout='junction4', future_seed=j, redraw_routes=True)
    np.testing.assert_array_equal(s.tracks[:, :t + 1], log.tracks[:, :t + 1])
  with pytest.raises(ValueError, match='redraw_routes / redraw_drivers need a future_seed'):
    generate_scene(3, redraw_routes=True)
  with pytest.raises(ValueError, match='redraw_routes / redraw_drivers need a future_seed'):
    generate_scene(3, redraw_drivers=True)


def test_redraw_drivers_draws_the_hidden_parameters_again_from_the_prior():
  """At the switch every other vehicle's driver parameters are drawn again, uniform within
  DRIVER_PRIOR, differently per future seed; the EV keeps its own; before the switch nothing
  changes. A vehicle in free flow then heads for another desired speed."""
  from jaxplan.data.layouts import LAYOUTS
  from jaxplan.data.synthetic import DRIVER_PRIOR
  from jaxplan.data.traffic import Network, Simulator, Vehicle
  lay = LAYOUTS['straight'](np.random.default_rng(0))
  net = Network.create(lay)
  lid = lay.entries[0]
  end = float(net.cum[lid][-1])

  def run(future_seed, prior):
    mk = lambda s, ev: Vehicle(path=[lid], offsets=[0.0, end], s=s, v=5.0, length=4.5, width=2.0,
                               v_factor=1.0, headway=1.5, a_max=1.5, b_comf=2.0, gap_accept=2.0,
                               is_ev=ev)
    vehs = [mk(5.0, True), mk(60.0, False)]
    sim = Simulator(net, vehs, [], 0.1, np.random.default_rng(0),
                    np.random.default_rng([1, future_seed]), switch_step=9, driver_prior=prior)
    xs = []
    for _ in range(40):
      sim.step()
      xs.append(vehs[1].s)
    return vehs, np.array(xs)

  (ev0, other0), xs0 = run(0, DRIVER_PRIOR)
  _, xs1 = run(1, DRIVER_PRIOR)
  _, xs_kept = run(0, None)
  np.testing.assert_array_equal(xs0[:10], xs_kept[:10])           # the past: the same bits
  for name, (lo, hi) in DRIVER_PRIOR.items():
    assert lo <= getattr(other0, name) <= hi, name
  assert (ev0.v_factor, ev0.a_max, ev0.headway) == (1.0, 1.5, 1.5)   # the EV keeps its own
  assert other0.v_factor != 1.0 and other0.a_max != 1.5
  # free flow from 5 m/s: the future depends on the re-drawn a_max and desired speed
  assert abs(xs0[-1] - xs1[-1]) > 0.05 and abs(xs0[-1] - xs_kept[-1]) > 0.05


def test_generator_redraw_drivers_keeps_the_log_past():
  log = generate_scene(5)
  t = 19
  s = generate_scene(5, future_seed=0, redraw_drivers=True)
  np.testing.assert_array_equal(s.tracks[:, :t + 1], log.tracks[:, :t + 1])
  assert not np.array_equal(np.nan_to_num(s.tracks[:, t + 1:]), np.nan_to_num(log.tracks[:, t + 1:]))


def test_hidden_agents_leave_the_simulation_at_now():
  """A slow leader hidden at the switch: from then on the follower drives as if alone (the
  same positions as a simulator holding only the follower from its state at now), where with
  the leader it brakes; the hidden row is recorded valid up to now and invalid after it, and
  the past is the same bits. The generator's past is kept too, and hiding nobody is the log."""
  import copy
  from jaxplan.data.layouts import LAYOUTS
  from jaxplan.data.traffic import Network, Simulator, Vehicle
  lay = LAYOUTS['straight'](np.random.default_rng(0))
  net = Network.create(lay)
  lid = lay.entries[0]
  end = float(net.cum[lid][-1])
  mk = lambda s, v, ev: Vehicle(path=[lid], offsets=[0.0, end], s=s, v=v, length=4.5, width=2.0,
                                v_factor=1.0, headway=1.5, a_max=1.5, b_comf=2.0,
                                gap_accept=2.0, is_ev=ev)

  def sim(hidden):
    return Simulator(net, [mk(5.0, 8.0, True), mk(30.0, 1.0, False)], [], 0.1,
                     np.random.default_rng(0), np.random.default_rng(1), switch_step=9,
                     hidden=hidden)

  tracks = {h: sim(h).run(0, 40) for h in ((), (1,))}
  np.testing.assert_array_equal(tracks[()][:, :11], tracks[(1,)][:, :11])   # up to now (step 10)
  assert tracks[(1,)][1, :11, VALID].all() and not tracks[(1,)][1, 11:, VALID].any()
  a = sim((1,))
  for _ in range(10):
    a.step()
  alone = Simulator(net, [copy.deepcopy(a.veh[0])], [], 0.1, np.random.default_rng(0),
                    np.random.default_rng(1), switch_step=0)
  for _ in range(29):
    a.step()
    alone.step()
    np.testing.assert_allclose(a.position(a.veh[0]), alone.position(alone.veh[0]), atol=1e-9)
  x_kept, x_hidden = tracks[()][0, -1, X], tracks[(1,)][0, -1, X]
  assert abs(x_hidden - x_kept) > 1.0     # the leader held it back
  with pytest.raises(ValueError, match='EV cannot be hidden'):
    sim((0,))
  with pytest.raises(ValueError, match=r'hidden rows must be in \[0, 2\)'):
    sim((2,))
  log = generate_scene(5)
  s = generate_scene(5, hidden=(3, 4))
  np.testing.assert_array_equal(s.tracks[:, :20], log.tracks[:, :20])
  assert not s.valid[[3, 4], 20:].any() and s.valid[[3, 4], 19].all()
  np.testing.assert_array_equal(generate_scene(5, hidden=()).tracks, log.tracks)


@pytest.mark.parametrize('name', ['junction4', 'tjunction', 'merge'])
def test_no_conflict_zone_between_a_lane_and_its_successor(name):
  """A lane flows into its successor, so a vehicle there follows (IDM) rather than yields. Until
  2026-12-22 the check missed the pairs listed with the higher id first (connector -> exit lane),
  and a vehicle on a connector could stop for its own follower."""
  from jaxplan.data.layouts import LAYOUTS
  from jaxplan.data.traffic import Network
  lay = LAYOUTS[name](np.random.default_rng(1))
  net = Network.create(lay)
  succ = {(l.id, s) for l in lay.lanes for s in l.successors}
  zones = {(a, c[0]) for a, cs in net.conflicts.items() for c in cs}
  assert zones
  assert not zones & (succ | {(b, a) for a, b in succ})
  assert all((b, a) in zones for a, b in zones)                 # symmetric
