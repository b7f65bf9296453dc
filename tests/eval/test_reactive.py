import dataclasses

import numpy as np
import pytest

from jaxplan.data.features import FeatureConfig
from jaxplan.eval.closed_loop import ClosedLoopConfig, simulate
from jaxplan.eval.reactive import IDMConfig, idm_accel
from jaxplan.scene import VALID, X
from tests.data.scenes import scene_from_tracks, straight_lanes, track

FCFG = FeatureConfig()
IDM = ClosedLoopConfig(agents='idm', horizon=7.0)
LOG = ClosedLoopConfig(agents='log', horizon=7.0)


def test_idm_acceleration_matches_the_formula_by_hand():
  c = IDMConfig()
  # s* = 2 + 10 * 1.5 = 17 (no closing); a = 2 (1 - (10/20)^4 - (17/30)^2)
  np.testing.assert_allclose(idm_accel(10.0, 20.0, 30.0, 0.0, c),
                             2.0 * (1 - 0.5 ** 4 - (17 / 30) ** 2), rtol=1e-12)
  # closing at 5 m/s adds v dv / (2 sqrt(ab)) = 50 / (2 sqrt 6)
  s_star = 17 + 50 / (2 * np.sqrt(6.0))
  np.testing.assert_allclose(idm_accel(10.0, 20.0, 30.0, 5.0, c),
                             2.0 * (1 - 0.5 ** 4 - (s_star / 30) ** 2), rtol=1e-12)
  np.testing.assert_allclose(idm_accel(10.0, 20.0, np.inf, 0.0, c), 2.0 * (1 - 0.5 ** 4))
  assert idm_accel(0.0, 10.0, 2.0, 0.0, c) == pytest.approx(0.0)    # standing at exactly s0


def _stand_still(batch, step=0):
  b, t = batch.future.shape[0], batch.future.shape[2]
  return np.zeros((b, t, 4))


def _follower_scene(lateral=0.0):
  """EV waits at x = 0; an agent 30 m behind it on its path (or `lateral` m beside) drives
  through at 10 m/s in the log."""
  s = 90
  t = np.arange(s) * 0.1
  ev = track(np.zeros(s), np.zeros(s), speed=0.0)
  follower = track(-30.0 + 10.0 * (t - 1.9), np.full(s, lateral), speed=10.0)
  return scene_from_tracks([ev, follower], lanes=straight_lanes(n=3))


def test_a_follower_brakes_behind_a_waiting_ev_instead_of_running_into_it():
  sc = _follower_scene()
  (e_log,) = simulate(_stand_still, [sc], FCFG, LOG)
  assert e_log['status'] == 'collision'                              # log replay: rear-ended
  assert e_log['collision_ahead'] == 0.0                             # ... from behind
  (e,) = simulate(_stand_still, [sc], FCFG, IDM)
  assert e['status'] == 'horizon' and e['collision'] == 0.0


def test_reactive_follower_stops_at_about_the_standing_gap_and_never_passes_its_log():
  sc = _follower_scene()
  tracks = _run_and_get_tracks(sc)
  x = tracks[1, sc.current_index:, X]
  logged = sc.tracks[1, sc.current_index:, X]
  assert np.all(x <= logged + 1e-9)
  assert np.all(np.diff(x) >= -1e-9)                                 # never reverses
  gap = 0.0 - x - 4.5                                                # bumper to bumper
  # IDM creeps toward the standing gap s0 = 2 m from above: never below it, nearly stopped
  # within 7 s (at 0.2 m/s, 4.2 m behind the EV's bumper, in this run)
  assert gap.min() > 2.0 and gap[-1] < 5.0 and (x[-1] - x[-2]) / 0.1 < 0.5


def test_a_slow_follower_whose_log_ends_short_of_the_ev_still_sees_it():
  # creeping at 0.5 m/s, the follower's whole logged path (x = -9.7 .. -4.5) ends where its front
  # touches the waiting EV's rear: the EV lies beyond the logged path, not on it
  s = 90
  t = np.arange(s) * 0.1
  ev = track(np.zeros(s), np.zeros(s), speed=0.0)
  follower = track(-4.5 - 0.5 * (8.9 - t), np.zeros(s), speed=0.5)
  sc = scene_from_tracks([ev, follower], lanes=straight_lanes(n=3))
  (e_log,) = simulate(_stand_still, [sc], FCFG, LOG)
  assert e_log['status'] == 'collision'
  (e,) = simulate(_stand_still, [sc], FCFG, IDM)
  assert e['status'] == 'horizon'


def test_agents_the_ev_does_not_obstruct_replay_their_log_exactly():
  sc = _follower_scene(lateral=-7.0)                                  # two lanes to the right
  tracks = _run_and_get_tracks(sc)
  np.testing.assert_array_equal(tracks[1], sc.tracks[1])


def _run_and_get_tracks(sc):
  """Simulates with IDM agents and returns the simulated tracks (via a recording planner)."""
  from jaxplan.eval import closed_loop as cl
  seen = {}
  orig = cl._episode

  def record(log, sim, *rest):
    seen['tracks'] = sim.tracks.copy()
    return orig(log, sim, *rest)
  cl._episode = record
  try:
    (e,) = simulate(_stand_still, [sc], FCFG, IDM)
  finally:
    cl._episode = orig
  assert e['status'] == 'horizon'
  return seen['tracks'][:, :sc.current_index + e['steps'] + 1]


def test_unknown_agent_model_is_a_clear_error():
  with pytest.raises(ValueError, match='agents'):
    ClosedLoopConfig(agents='social-force')
