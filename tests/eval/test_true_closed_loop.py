import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.data.features import FeatureConfig, make_sample
from jaxplan.data.synthetic import generate_scene
from jaxplan.eval import true_closed_loop as tcl
from jaxplan.eval.closed_loop import ClosedLoopConfig, simulate
from jaxplan.model import SolverSettings
from jaxplan.planner import PlannerConfig
from jaxplan.scene import VALID, X, Y
from tests.data.scenes import scene_from_tracks, track
from tests.helpers import WEIGHTS

FCFG = FeatureConfig()
TERMS = ('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy', 'lane_heading', 'safety')
PCFG = PlannerConfig(terms=TERMS)
W = {k: jnp.float32(WEIGHTS[k]) for k in TERMS}
SETTINGS = SolverSettings(iterations=20, step_size=0.2, tol=1e-2)


def _road(seed=0, lead_speed=6.0, steps=80):
  """EV at 10 m/s on a straight road, a slower lead vehicle 30 m ahead, a parked car beside."""
  t = np.arange(steps) * 0.1
  ev = track(10.0 * (t - 1.9), np.zeros(steps), speed=10.0)
  lead = track(30.0 + lead_speed * (t - 1.9) + seed, np.zeros(steps), speed=lead_speed)
  parked = track(np.full(steps, 15.0), np.full(steps, -3.5))
  return scene_from_tracks([ev, lead, parked])


def _shifted(scene, row, from_step, dy):
  """A copy of scene whose track `row` is moved dy m sideways from step from_step on."""
  tr = scene.tracks.copy()
  tr[row, from_step:, Y] += dy
  return dataclasses.replace(scene, tracks=tr)


def test_draws_are_kept_while_they_stay_within_the_tolerance_of_what_was_observed():
  log = _road()
  t0 = log.current_index
  draws = [_shifted(log, 1, t0 + 5, 3.0), _shifted(log, 1, t0 + 10, 1.0),
           _shifted(log, 2, t0 + 2, 0.3), log]
  # before any draw deviates, every one is kept: draw order, at most m
  assert [tcl.deviation(d, log, t0 + 1) for d in draws] == [0.0] * 4
  np.testing.assert_array_equal(tcl.consistent_draws(draws, log, t0 + 1, 4), [0, 1, 2, 3])
  np.testing.assert_array_equal(tcl.consistent_draws(draws, log, t0 + 1, 2), [0, 1])
  # at t0 + 7: draw 0 is 3 m off (rejected), draw 2 0.3 m (kept at 0.5 m), draw 1 not yet
  np.testing.assert_allclose([tcl.deviation(d, log, t0 + 7) for d in draws], [3, 0, 0.3, 0])
  np.testing.assert_array_equal(tcl.consistent_draws(draws, log, t0 + 7, 4), [1, 2, 3])
  np.testing.assert_array_equal(tcl.consistent_draws(draws, log, t0 + 7, 4, 0.2), [1, 3])
  # the deviation is the largest since now: draw 1, 1 m off from t0 + 10, stays rejected
  np.testing.assert_array_equal(tcl.consistent_draws(draws, log, t0 + 12, 4), [2, 3])
  # none kept: the nearest alone
  np.testing.assert_array_equal(tcl.consistent_draws(draws[:2], log, t0 + 12, 4), [1])
  # the EV's own track never counts
  assert tcl.deviation(_shifted(log, 0, t0, 10.0), log, t0 + 12) == 0.0
  # an agent invalid in the draw is not compared where it is invalid
  gone = log.tracks.copy()
  gone[1, t0 + 3:, VALID] = 0.0
  gone[1, t0 + 3:, X] += 50.0
  assert tcl.deviation(dataclasses.replace(log, tracks=gone), log, t0 + 20) == 0.0
  with pytest.raises(ValueError, match='not a draw of this scene'):
    tcl.deviation(scene_from_tracks([log.tracks[0], log.tracks[1]]), log, t0)


def test_the_log_as_a_draw_gives_the_samples_own_future():
  """draw_futures of the scene itself is make_sample's future where that is valid, and holds
  the last valid state where it is not (an agent that leaves, the end of the log)."""
  scene = generate_scene(3)
  t = scene.current_index
  tr = scene.tracks.copy()
  s0 = make_sample(scene, t, FCFG)
  rows = np.r_[scene.sdc_index, tcl.select_agents(scene, t, FCFG.num_agents)]
  leaver = rows[1]
  tr[leaver, t + 8:, VALID] = 0.0                     # the nearest agent leaves after 0.8 s
  scene = dataclasses.replace(scene, tracks=tr)
  s = make_sample(scene, t, FCFG)
  fut = tcl.draw_futures([scene], scene, t, FCFG)[0]
  ok = s.future_valid
  np.testing.assert_allclose(fut[ok], s.future[ok], atol=1e-9)
  assert not ok[1, 7:].any() and ok[1, :7].all()
  np.testing.assert_allclose(fut[1, 7:], np.broadcast_to(s.future[1, 6], fut[1, 7:].shape),
                             atol=1e-9)
  np.testing.assert_allclose(fut[2:len(rows)], s0.future[2:len(rows)], atol=1e-9)
  # near the end of the log: the last logged state held
  late = scene.num_steps - 5
  fl = tcl.draw_futures([scene], scene, late, FCFG)[0]
  sl = make_sample(scene, late, FCFG, partial_future=True)
  np.testing.assert_allclose(fl[0, :4], sl.future[0, :4], atol=1e-9)
  np.testing.assert_allclose(fl[0, 4:], np.broadcast_to(sl.future[0, 3], fl[0, 4:].shape),
                             atol=1e-9)


@pytest.fixture(scope='module')
def road_episodes():
  """Closed loop (log replay, 1.5 s) of two road scenes, every true-distribution row, with
  draws that all equal the log but one that moves the lead vehicle into the EV's lane ahead."""
  scenes = [_road(0), _road(1, lead_speed=3.0)]
  draws = [[sc, sc, sc] for sc in scenes]
  cfg = ClosedLoopConfig(horizon=1.5)
  out = {}
  for kind in tcl.KINDS:
    fn = tcl.plan_fn(draws, kind, 2, FCFG, W, PCFG, SETTINGS)
    assert fn.observes_world
    out[kind] = simulate(fn, scenes, FCFG, cfg)
  return scenes, out


def test_draws_equal_to_the_log_plan_like_the_oracle(road_episodes):
  """With every draw equal to the log, CVaR over them, the nearest draw and their medoid are
  the oracle's problem: the same closed-loop trajectories (to float tolerance over 15
  re-plans of 20 iterations)."""
  scenes, eps = road_episodes
  for kind in ('cvar', 'one', 'medoid'):
    for a, b in zip(eps[kind], eps['oracle']):
      assert a['status'] == b['status'] == 'horizon' and a['steps'] == 15
      np.testing.assert_allclose(a['traj'][:, :2], b['traj'][:, :2], atol=2e-2)
  for e in eps['oracle']:
    assert np.isfinite(e['traj']).all() and e['progress'] > 5.0


def test_a_dangerous_draw_is_hedged_against_until_the_observation_rules_it_out():
  """A draw in which the parked car pulls into the EV's lane 10 m ahead 0.8 s after now: it
  matches the observed (log) until then, so CVaR over {log, danger} brakes for it at the first
  8 re-plans, and afterwards plans against the log alone; the first kept draw is the log at
  every re-plan, so that row drives like the oracle."""
  log = _road(0)
  t0 = log.current_index
  tr = log.tracks.copy()
  tr[2, t0 + 8:, Y] = 0.0                        # into the EV's lane at x = 15 m
  danger = dataclasses.replace(log, tracks=tr)
  cfg = ClosedLoopConfig(horizon=1.5)
  run = lambda kind: simulate(tcl.plan_fn([[log, danger]], kind, 2, FCFG, W, PCFG, SETTINGS),
                              [log], FCFG, cfg)[0]
  cvar, one, oracle = run('cvar'), run('one'), run('oracle')
  np.testing.assert_allclose(one['traj'][:, :2], oracle['traj'][:, :2], atol=2e-2)
  assert cvar['progress'] < one['progress'] - 1.0
  # after the danger draw is ruled out (step 8 on) CVaR's plan speeds up again
  speed = np.linalg.norm(np.diff(cvar['traj'][:, :2], axis=0), axis=-1) / 0.1
  assert speed[-1] > speed[8] + 0.1
  with pytest.raises(ValueError, match='kind must be one of'):
    tcl.plan_fn([[log]], 'mean', 2, FCFG, W, PCFG, SETTINGS)
