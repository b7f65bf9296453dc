import numpy as np

from bench.predictor_errors import per_agent_errors


def test_per_agent_errors_by_hand():
  """One scene, 2 samples, 2 agents, 2 steps; agent 1's second step unlogged. Sample 0 puts
  agent 0 on the log and agent 1 4 m off; sample 1 puts agent 0 1 m off and agent 1 on it."""
  fut = np.zeros((1, 2, 2, 2))
  s = np.zeros((1, 2, 2, 2, 2))
  s[0, 0, 1, :, 0] = 4.0               # sample 0: agent 1 off by 4 m at both steps
  s[0, 1, 0, :, 1] = 1.0               # sample 1: agent 0 off by 1 m at both steps
  s[0, 1, 1, 1, 0] = 100.0             # ... and agent 1 far off at its unlogged step
  valid = np.array([[[True, True], [True, False]]])
  mean, marginal, joint = per_agent_errors(s, fut, valid)
  np.testing.assert_allclose(marginal, [[0.0, 0.0]])
  # the mean of the samples: agent 0 at (0, 0.5), agent 1 at (2, 0) at its logged step
  np.testing.assert_allclose(mean, [[0.5, 2.0]])
  # scene ADE over the 3 logged (agent, step)s: sample 0 (0 + 0 + 4) / 3, sample 1 (1 + 1 + 0) / 3
  np.testing.assert_allclose(joint, [[1.0, 0.0]])


def test_coverage_by_spread_by_hand():
  """One scene, 2 agents, 3 true draws, 1 sample. Agent 0's draws all end at (0, 0) (spread 0),
  the sample 1 m away: covered. Agent 1's draws end at x = 0, 0 and 6, the second invalid at its
  final step and left out: the valid ones' mean is x = 3, their spread 3 m (the >= 3 m class);
  the sample ends at x = 5: the third draw is covered (1 m), the first is not (5 m)."""
  from bench.predictor_errors import coverage_by_spread
  draws = np.zeros((1, 3, 2, 2))
  draws[0, 2, 1, 0] = 6.0
  samples = np.zeros((1, 1, 2, 2))
  samples[0, 0, 0, 1] = 1.0
  samples[0, 0, 1, 0] = 5.0
  ok = np.ones((1, 3, 2), bool)
  ok[0, 1, 1] = False
  out = coverage_by_spread(samples, draws, ok)
  assert list(out) == ['all', '[0, 1) m', '[1, 3) m', '>= 3 m']
  np.testing.assert_allclose(out['[0, 1) m'], (1.0, 3 / 5, 1.0))
  np.testing.assert_allclose(out['>= 3 m'], (0.5, 2 / 5, 3.0))      # distances 5 and 1
  np.testing.assert_allclose(out['all'], (4 / 5, 1.0, 9 / 5))
  assert out['[1, 3) m'][1] == 0.0 and np.isnan(out['[1, 3) m'][0])


def test_precision_by_speed_by_hand():
  """One scene, 2 agents, 2 true draws, 2 samples. Agent 0 (standing, 0.2 m/s) ends at (0, 0)
  in both draws, heading +x; its samples end at (1, 0) (1 m along: precise) and (0, 3) (3 m
  across: not). Agent 1 (12 m/s) ends at (10, 0) heading +y (pi / 2) in draw 0, and in draw 1
  far away, invalid at its final step (left out); its samples end at (10, 4) (4 m along) and
  (11, 0) (1 m across: precise)."""
  from bench.predictor_errors import precision_by_speed
  draws = np.zeros((1, 2, 2, 3))
  draws[0, :, 1] = (10.0, 0.0, np.pi / 2)
  draws[0, 1, 1, :2] = (11.0, 0.0)           # would be nearest to sample 1 were it valid
  ok = np.array([[[True, True], [True, False]]])
  samples = np.zeros((1, 2, 2, 2))
  samples[0, 0, 0] = (1.0, 0.0)
  samples[0, 1, 0] = (0.0, 3.0)
  samples[0, 0, 1] = (10.0, 4.0)
  samples[0, 1, 1] = (11.0, 0.0)
  out = precision_by_speed(samples, draws, ok, np.array([[0.2, 12.0]]))
  assert list(out) == ['all', '[0, 0.5)', '[0.5, 5)', '[5, 10)', '>= 10']
  np.testing.assert_allclose(out['[0, 0.5)'], (0.5, 0.5, 2.0, 0.5, 1.5), atol=1e-12)
  np.testing.assert_allclose(out['>= 10'], (0.5, 0.5, 2.5, 2.0, 0.5), atol=1e-12)
  np.testing.assert_allclose(out['all'], (0.5, 1.0, 2.25, 1.25, 1.0), atol=1e-12)
  assert out['[0.5, 5)'][1] == 0.0 and np.isnan(out['[0.5, 5)'][0])
