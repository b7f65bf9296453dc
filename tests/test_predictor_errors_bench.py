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
