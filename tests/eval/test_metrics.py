import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.eval import metrics as M


def _one_step(ev, ag, ev_size=(4.0, 2.0), ag_size=(4.0, 2.0), method='box'):
  plan = jnp.asarray([[ev]], jnp.float32)                      # [1, 1, 3]
  agents = jnp.asarray([[[ag]]], jnp.float32)                  # [1, 1, 1, 3]
  hit, first = M.collision(plan, jnp.asarray([ev_size]), agents, jnp.asarray([[ag_size]]),
                           jnp.ones((1, 1, 1), bool), method)
  return bool(hit[0]), int(first[0])


def test_boxes_that_just_touch_or_just_miss_rotated():
  # both 4 x 2 boxes rotated by 30 degrees, side by side along their own lateral axis:
  # centres 2.0 m apart laterally touch (widths 1 + 1); 2.02 m apart miss.
  th = np.pi / 6
  lat = np.array([-np.sin(th), np.cos(th)])
  for gap, expect in ((1.99, True), (2.02, False)):
    p = lat * gap
    assert _one_step((0, 0, th), (p[0], p[1], th))[0] is expect, gap
  # a box rotated by 45 degrees whose corner reaches a box at the origin: corner at
  # distance sqrt(2) * 1 = 1.414 from its centre; touching the front face x = 2 of the other.
  for cx, expect in ((2 + np.sqrt(2) - 0.01, True), (2 + np.sqrt(2) + 0.01, False)):
    assert _one_step((0, 0, 0), (cx, 0, np.pi / 4), ag_size=(2.0, 2.0))[0] is expect, cx


def test_collision_masks_invalid_agents_and_reports_the_first_step():
  t = 6
  plan = jnp.stack([jnp.arange(t) * 2.0, jnp.zeros(t), jnp.zeros(t)], -1)[None]
  agents = jnp.zeros((1, 2, t, 3)).at[0, 0, :, 0].set(8.0)         # parked at x = 8
  agents = agents.at[0, 1, :, 0].set(plan[0, :, 0])                # on top of the EV, invalid
  valid = jnp.ones((1, 2, t), bool).at[0, 1].set(False)
  size = jnp.full((1, 2, 2), 2.0).at[..., 0].set(4.0)
  hit, first = M.collision(plan, jnp.asarray([[4.0, 2.0]]), agents, size, valid)
  assert bool(hit[0]) and int(first[0]) == 2                        # x = 4: fronts touch at 6
  valid = valid.at[0, 0].set(False)
  hit, first = M.collision(plan, jnp.asarray([[4.0, 2.0]]), agents, size, valid)
  assert not bool(hit[0]) and int(first[0]) == t


def test_collision_ahead_separates_driving_into_an_agent_from_being_run_into():
  # EV heading 90 degrees (north) at the origin; overlapping agents 3 m north / 3 m south
  size, ev = jnp.full((1, 1, 2), 2.0).at[..., 0].set(4.0), jnp.asarray([[4.0, 2.0]])
  plan = jnp.asarray([[[0.0, 0.0, np.pi / 2]]])
  for dy, ahead in ((3.0, True), (-3.0, False)):
    agents = jnp.asarray([[[[0.0, dy, np.pi / 2]]]])
    ok = jnp.ones((1, 1, 1), bool)
    assert bool(M.collision(plan, ev, agents, size, ok)[0][0])
    assert bool(M.collision_ahead(plan, ev, agents, size, ok)[0]) is ahead, dy
    assert not bool(M.collision_ahead(plan, ev, agents, size, ~ok)[0])     # masked
  far = jnp.asarray([[[[0.0, 9.0, 0.0]]]])                                  # ahead, no overlap
  assert not bool(M.collision_ahead(plan, ev, far, size, jnp.ones((1, 1, 1), bool))[0])


def test_dipp_circle_collision_threshold():
  # two 4 x 2 cars head to head: 3 centres each at 0, +-1; threshold (2 + 2) / sqrt(3.8) = 2.052
  thr = 4 / np.sqrt(3.8)
  for d, expect in ((2 + thr - 0.01, True), (2 + thr + 0.01, False)):
    assert _one_step((0, 0, 0), (d, 0, 0), method='circle')[0] is expect
  c, use = M.circle_centers(jnp.zeros((1, 1, 3)), jnp.asarray([[9.0, 2.0]]))
  assert use.tolist() == [[True, True, True, True, True]]
  np.testing.assert_allclose(sorted(np.asarray(c[0, 0, :, 0])), [-3.5, -1.75, 0, 1.75, 3.5])
  _, use = M.circle_centers(jnp.zeros((1, 1, 3)), jnp.asarray([[3.0, 2.0]]))
  assert use.tolist() == [[False, True, True, False, False]]


def test_off_route_at_4p9_and_5p1_m():
  route = jnp.stack([jnp.linspace(-30, 170, 200), jnp.zeros(200), jnp.zeros(200)], -1)[None]
  for y, expect in ((4.9, False), (5.1, True)):
    plan = jnp.stack([jnp.linspace(0, 50, 50), jnp.zeros(50).at[30].set(y)], -1)[None]
    assert bool(M.off_route(plan, route)[0]) is expect
  # between two route vertices the distance is to the segment, not the nearest vertex
  np.testing.assert_allclose(M.route_distance(jnp.asarray([[[0.5, 4.9]]]), route)[0, 0], 4.9,
                             rtol=1e-6)
  plan = jnp.asarray([[[0.0, 9.0], [1.0, 0.0]]])
  assert not bool(M.off_route(plan, route, valid=jnp.asarray([[False, True]]))[0])


def test_constant_acceleration_gives_exact_acc_and_zero_jerk():
  t = np.arange(51) * 0.1
  x = 2.0 * t + 0.5 * 1.5 * t ** 2
  traj = jnp.asarray(np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)[None], jnp.float32)
  d = M.dynamics(traj, jnp.ones((1, 51), bool))
  np.testing.assert_allclose(float(d['acc'][0][0]), 1.5, rtol=1e-3)
  assert float(d['jerk'][0][0]) < 1e-2 and float(d['lat_acc'][0][0]) < 1e-4


def test_circle_at_constant_speed_lateral_acceleration_definitions():
  v, r = 10.0, 25.0
  t = np.arange(51) * 0.1
  ang = v * t / r
  traj = np.stack([r * np.sin(ang), r * (1 - np.cos(ang)), ang], -1)[None]
  d = M.dynamics(jnp.asarray(traj, jnp.float32), jnp.ones((1, 51), bool))
  np.testing.assert_allclose(float(d['lat_acc_curv'][0][0]), v ** 2 / r, rtol=1e-3)
  # DIPP's definition differentiates the body-frame lateral velocity: ~0 on a circle
  assert float(d['lat_acc'][0][0]) < 0.05 and float(d['acc'][0][0]) < 0.05


def test_dynamics_respects_validity():
  t = np.arange(20) * 0.1
  x = np.where(t < 1.0, 3.0 * t, 1e3)                                  # garbage after step 9
  traj = jnp.asarray(np.stack([x, 0 * x, 0 * x], -1)[None], jnp.float32)
  d = M.dynamics(traj, jnp.asarray(t < 1.0)[None])
  assert float(d['acc'][0][0]) < 1e-3 and bool(d['acc'][1][0])


def test_min_ade_fde_on_a_toy_set():
  gt = jnp.zeros((1, 2, 4, 2))
  s = jnp.zeros((1, 3, 2, 4, 2))
  s = s.at[0, 0, :, :, 0].set(1.0)                 # sample 0: every point 1 m off
  s = s.at[0, 1, 0, :, 0].set(jnp.asarray([0.0, 0.0, 0.0, 4.0]))   # agent 0 off at the end
  s = s.at[0, 2, 1, :, 1].set(2.0)                 # sample 2: agent 1 2 m off everywhere
  valid = jnp.ones((1, 2, 4), bool)
  ade, fde, ok = M.min_ade_fde(s, gt, valid)
  # ADE: [1, 4/8 = 0.5, 8/8 = 1]; FDE: [1, 2, 1]
  np.testing.assert_allclose([float(ade[0]), float(fde[0])], [0.5, 1.0])
  valid = valid.at[0, 0].set(False)                # only agent 1 counts: ADE [1, 0, 2]
  ade, fde, ok = M.min_ade_fde(s, gt, valid)
  np.testing.assert_allclose([float(ade[0]), float(fde[0])], [0.0, 0.0])
  assert bool(ok[0])


def test_planning_l2_horizons():
  plan = jnp.zeros((1, 50, 2)).at[0, :, 0].set(jnp.arange(50) * 0.1)
  out = M.planning_l2(plan, jnp.zeros((1, 50, 2)), jnp.ones((1, 50), bool))
  np.testing.assert_allclose([float(out[k][0][0]) for k in ('1s', '3s', '5s')], [0.9, 2.9, 4.9],
                             rtol=1e-6)


def test_bad_collision_method():
  with pytest.raises(ValueError, match='circle'):
    _one_step((0, 0, 0), (9, 0, 0), method='disc')


def test_sample_diversity():
  s = jnp.zeros((1, 3, 2, 4, 2))
  s = s.at[0, 1, 0, -1, 0].set(3.0)          # agent 0: endpoints 0, 3, 0 -> pairs 3,3,0 (x2)/6
  s = s.at[0, 2, 1, -1, 1].set(9.0)          # agent 1 (masked out): would give 6
  got = M.sample_diversity(s, jnp.asarray([[True, False]]))
  np.testing.assert_allclose(float(got[0]), 2.0, rtol=1e-6)


def test_min_speed_is_negative_only_when_moving_backwards():
  # forward 1 m per step, then 0.5 m back: 10, 10, -5 m/s; headings 0
  fwd_back = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [1.5, 0, 0]], np.float32)
  # facing -x and driving that way: forward at 10 m/s
  facing_back = np.array([[0, 0, np.pi], [-1, 0, np.pi], [-2, 0, np.pi], [-3, 0, np.pi]],
                         np.float32)
  traj = jnp.asarray(np.stack([fwd_back, facing_back]))
  valid = jnp.ones((2, 4), bool)
  v, ok = M.min_speed(traj, valid, 0.1)
  np.testing.assert_allclose(v, [-5.0, 10.0], rtol=1e-5)
  assert np.asarray(ok).all() and float(v[0]) < M.REVERSING_SPEED < float(v[1])
  v, ok = M.min_speed(traj, valid.at[0, 3].set(False), 0.1)     # the backward step is invalid
  np.testing.assert_allclose(v[0], 10.0, rtol=1e-5)
  v, ok = M.min_speed(traj, jnp.zeros((2, 4), bool).at[:, 0].set(True), 0.1)
  assert not np.asarray(ok).any()


def test_braking_plan_and_avoidable_drove_into_on_hand_solved_cases():
  # braking at 5 m/s^2 from 10 m/s: stops after 2 s and 10 m, then stays
  br = M.braking_plan(jnp.asarray([[0.0, 0.0, 0.0, 10.0]]), 50, 0.1, 5.0)
  np.testing.assert_allclose(br[0, 9, 0], 10 * 1.0 - 2.5 * 1.0, atol=1e-5)    # s(1 s) = 7.5 m
  np.testing.assert_allclose(br[0, 19:, 0], 10.0, atol=1e-5)
  t = 0.1 * np.arange(1, 51)
  plan = jnp.asarray(np.stack([10 * t, 0 * t, 0 * t], -1)[None], jnp.float32)   # keeps 10 m/s
  ev = jnp.asarray([[0.0, 0.0, 0.0, 10.0]])
  size = jnp.asarray([[4.0, 2.0]])
  out = {}
  for centre in (6.0, 40.0):                   # a stopped car 6 m (gap 2 m) or 40 m ahead
    agents = jnp.asarray(np.tile([centre, 0.0, 0.0], (1, 1, 50, 1)), jnp.float32)
    valid = jnp.ones((1, 1, 50), bool)
    into = bool(M.collision_ahead(plan, size, agents, size[:, None], valid)[0])
    avoid = bool(M.drove_into_avoidable(plan, ev, size, agents, size[:, None], valid, 0.1, 5.0)[0])
    out[centre] = (into, avoid)
  assert out[6.0] == (True, False)             # 2 m gap < 10 m braking distance: unavoidable
  assert out[40.0] == (True, True)             # braking stops 26 m short of it: avoidable


def test_scored_leaves_the_far_agents_out_of_every_metric(tiny):
  """A run observing more agents is scored on the nearest ones only (eval.scored_agents): agent
  3, 10 m off in every sample and in the plan's way, counts with every agent scored and not
  with the nearest 2."""
  from jaxplan.eval import baselines, open_loop
  b = jax.tree.map(lambda x: x[:1], tiny['batch'])
  a, t = b.future.shape[1], b.future.shape[2]
  assert a >= 4, 'the tiny config observes too few agents for this case'
  xs = jnp.arange(t, dtype=jnp.float32)
  fut = jnp.zeros_like(b.future).at[0, :, :, 1].set(jnp.arange(a, dtype=jnp.float32)[:, None] * 20.0)
  fut = fut.at[0, 3, :, 0].set(xs).at[0, 3, :, 1].set(0.0)       # agent 3 on the plan's path
  b = b.replace(future=fut, future_valid=jnp.zeros_like(b.future_valid).at[0, :4].set(True),
                agents_valid=jnp.zeros_like(b.agents_valid).at[0, :4].set(True),
                agents_size=jnp.full_like(b.agents_size, 2.0))
  pred = jnp.broadcast_to(fut, (1, 2) + fut.shape[1:])
  pred = pred.at[:, :, 1:3, :, 0].add(1.0).at[:, :, 3, :, 1].add(10.0)   # 1 m, 1 m, 10 m off
  plan = jnp.zeros((1, t, 3)).at[0, :, 0].set(xs)
  out = baselines.Outcome(plan=plan, predictions=pred, converged=jnp.ones(1))
  dt, amax = tiny['model'].planner.dt, tiny['model'].planner.max_accel
  every = open_loop.outcome_metrics(out, b, dt, amax)
  near = open_loop.outcome_metrics(out, M.scored(b, 2), dt, amax)
  np.testing.assert_allclose(float(every['min_ade'][0]), 4.0, rtol=1e-6)   # (1 + 1 + 10) / 3
  np.testing.assert_allclose(float(near['min_ade'][0]), 1.0, rtol=1e-6)
  assert bool(every['collision'][0]) and not bool(near['collision'][0])
  # 0 and every agent keep the batch as it is; the model's inputs are never touched
  assert M.scored(b, 0) is b and M.scored(b, a - 1) is b
  s = M.scored(b, 2)
  assert not bool(s.future_valid[0, 3:].any()) and bool(s.future_valid[0, :3].all())
  assert s.agents is b.agents and s.future is b.future
