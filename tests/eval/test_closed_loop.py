import numpy as np
import pytest

from jaxplan.data.features import FeatureConfig
from jaxplan.data.synthetic import generate_scene
from jaxplan.eval.closed_loop import ClosedLoopConfig, confidence, simulate
from tests.data.scenes import scene_from_tracks, track

FCFG = FeatureConfig()


def perfect(batch, step=0):
  """A 'planner' that returns the logged EV future."""
  return np.asarray(batch.future[:, 0])


def test_perfect_planner_reproduces_the_log():
  scenes = [generate_scene(s) for s in (0, 1)]
  eps = simulate(perfect, scenes, FCFG, ClosedLoopConfig(horizon=15.0))
  for sc, e in zip(scenes, eps):
    assert e['status'] == 'horizon' and e['success'] == 1.0
    assert e['steps'] == sc.num_steps - 1 - sc.current_index        # ran to the end of the log
    ok = np.isfinite(e['log'][:, 0])
    np.testing.assert_allclose(e['traj'][ok, :2], e['log'][ok, :2], atol=1e-3)
    assert e['l2_3s'] < 1e-3 and e['l2_5s'] < 1e-3
    assert np.isnan(e['l2_10s'])                                      # the 9 s log is too short
    np.testing.assert_allclose(e['acc'], e['human_acc'], rtol=1e-2, atol=1e-2)
    logged = e['log'][ok, :2]
    np.testing.assert_allclose(e['progress'],
                               np.linalg.norm(np.diff(logged, axis=0), axis=-1).sum(), rtol=1e-3)
  ci = confidence(eps)
  assert ci['success'][0] == 1.0 and ci['success'][2] == 2


def test_l2_is_only_reported_at_times_the_simulation_could_reach():
  """With a 3 s horizon there is no L2@5s (padding the 3 s point would compare it with the log
  2 s later); an episode stopped early by a collision is still padded with its last point."""
  scenes = [generate_scene(0)]
  e = simulate(perfect, scenes, FCFG, ClosedLoopConfig(horizon=3.0))[0]
  assert e['status'] == 'horizon' and e['l2_3s'] < 1e-3
  assert np.isnan(e['l2_5s']) and np.isnan(e['l2_10s'])
  crash = simulate(_straight, [_lead_vehicle_scene()], FCFG, ClosedLoopConfig(horizon=6.0))[0]
  assert crash['status'] == 'collision' and crash['steps'] == 36         # stopped at 3.6 s
  assert np.isfinite(crash['l2_5s']) and np.isnan(crash['l2_10s'])


def _lead_vehicle_scene(gap=40.0):
  s = 80
  t = np.arange(s) * 0.1
  ev = track(10.0 * (t - 1.9), np.zeros(s), speed=10.0)              # at x = 0 at step 19
  lead = track(np.full(s, gap), np.zeros(s), speed=0.0)              # stopped `gap` m ahead
  return scene_from_tracks([ev, lead])


def _straight(batch, step=0):
  """Keeps the current speed straight ahead."""
  b, t = batch.future.shape[0], batch.future.shape[2]
  k = np.arange(1, t + 1) * 0.1
  speed = np.hypot(batch.agents[:, 0, -1, 3], batch.agents[:, 0, -1, 4])
  x = speed[:, None] * k
  return np.stack([x, 0 * x, 0 * x, np.broadcast_to(speed[:, None], x.shape)], -1)


def test_driving_straight_through_a_stopped_lead_vehicle_collides_at_the_right_step():
  (e,) = simulate(_straight, [_lead_vehicle_scene()], FCFG, ClosedLoopConfig())
  # EV front (x + 2.25) meets the lead's rear (40 - 2.25) once x >= 35.5: at step 36 (x = 36)
  assert e['status'] == 'collision' and e['collision'] == 1.0 and e['success'] == 0.0
  assert e['collision_ahead'] == 1.0                                  # the EV drove into it
  assert e['collision_ahead_avoidable'] == 1.0      # braking at 5 m/s^2 stops in 10 m < 35.5 m
  assert e['steps'] == 36
  np.testing.assert_allclose(e['progress'], 36.0, rtol=1e-6)


def test_a_lead_closer_than_the_braking_distance_is_an_unavoidable_drove_into():
  """At 10 m/s braking at 5 m/s^2 needs 10 m, at 2 m/s^2 25 m: a stopped lead 13.5 m ahead
  (9 m between the boxes) is unavoidable, one 20 m ahead (15.5 m) is avoidable at 5 m/s^2 and
  not at 2 m/s^2."""
  for gap, decel, avoidable in ((13.5, 5.0, 0.0), (20.0, 5.0, 1.0), (20.0, 2.0, 0.0)):
    (e,) = simulate(_straight, [_lead_vehicle_scene(gap)], FCFG,
                    ClosedLoopConfig(brake_decel=decel))
    assert e['collision_ahead'] == 1.0, gap
    assert e['collision_ahead_avoidable'] == avoidable, (gap, decel)


def test_leaving_the_route_stops_the_episode():
  def veer(batch, step=0):
    b, t = batch.future.shape[0], batch.future.shape[2]
    out = np.zeros((b, t, 4))
    out[:, :, 0] = 1.0
    out[:, :, 1] = 1.0                                                 # 1 m left every step
    return out
  (e,) = simulate(veer, [_lead_vehicle_scene()], FCFG, ClosedLoopConfig())
  assert e['status'] == 'off_route' and e['steps'] == 6               # 6 m > 5 m from the lane


def test_recorded_frames_are_in_the_world_frame_and_animate(tmp_path):
  """record = 1: each step keeps the plan, the samples and the agents in the world frame. With
  the log as the plan and the logged futures as the one 'sample', the recorded plan and samples
  are the log's own future positions, the agents' rows the log's; the GIF has a frame per
  stride-th step."""
  from PIL import Image

  from jaxplan.eval.figures import episode_gif
  from jaxplan.scene import VALID, X, Y

  def with_samples(batch, step=0):
    return np.asarray(batch.future[:, 0]), np.asarray(batch.future)[:, None]

  sc = generate_scene(0)
  e0, e1 = simulate(with_samples, [sc, generate_scene(1)], FCFG, ClosedLoopConfig(horizon=1.0),
                    record=1)
  assert 'frames' not in e1 and len(e0['frames']) == e0['steps'] == 10
  tr = sc.tracks
  for fr in e0['frames']:
    t = fr['step']
    ev = sc.sdc_index
    np.testing.assert_allclose(fr['plan'], tr[ev, t + 1:t + 51][:, [X, Y]], atol=1e-3)
    np.testing.assert_allclose(fr['agents'][:, :2], tr[:, t][:, [X, Y]], atol=1e-6)
    # sample agent a (the window's a-th nearest) is some logged agent: its future matches one
    logged = tr[:, t + 1:t + 51][..., [X, Y]]                          # [N, 50, 2]
    ok = tr[:, t + 1:t + 51, VALID] > 0.5
    s = fr['samples'][0, 1]                                            # the nearest agent
    err = np.where(ok[..., None], np.abs(logged - s[None]), 0.0).max((1, 2))
    assert err.min() < 1e-3
  path = episode_gif(sc, e0, str(tmp_path / 'ep.gif'), stride=2)
  assert Image.open(path).n_frames == 5
  with pytest.raises(ValueError, match='no recorded frames'):
    episode_gif(sc, e1, str(tmp_path / 'none.gif'))
