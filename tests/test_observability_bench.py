import numpy as np

from bench.observability import ade, conditional_mean, summarise
from jaxplan.data.redraws import ROUTES


def test_conditional_mean_and_ade_skip_invalid_steps():
  """2 draws, 1 agent, 2 steps: draw 1 is unlogged at step 1 (its 100 m must not count), and
  no draw is valid for a second agent."""
  xy = np.zeros((2, 2, 2, 2))
  xy[0, 0, :, 0] = 2.0
  xy[1, 0, 0, 0] = 4.0
  xy[1, 0, 1, 0] = 100.0
  ok = np.array([[[True, True], [False, False]], [[True, False], [False, False]]])
  mean, valid = conditional_mean(xy, ok)
  np.testing.assert_allclose(mean[0], [[3.0, 0.0], [2.0, 0.0]])
  np.testing.assert_array_equal(valid, [[True, True], [False, False]])
  got = ade(mean, np.zeros((2, 2, 2)), valid)
  assert got[0] == 2.5 and np.isnan(got[1])


def test_summarise_by_hand():
  """One scene, one observed agent at 3 m/s, one step: its draws with every agent at x = 1 m,
  with the unobserved out at x = 4 m, the log at 0: shift 3, means 1 and 4, one draw 1 and 4."""
  def draws(x):
    return np.full((2, 1, 1, 2), [x, 0.0]), np.ones((2, 1, 1), bool)
  r = dict(speed=np.array([3.0]), log=np.zeros((1, 1, 2)), log_valid=np.ones((1, 1), bool),
           num_hidden=1, draws={})
  for routes in ROUTES:
    r['draws'][routes, False], r['draws'][routes, True] = draws(1.0), draws(4.0)
  cells = summarise([r])
  values, n = cells['kept', (0.5, 5.0)]
  np.testing.assert_allclose(values, [3.0, 1.0, 4.0, 1.0, 4.0])
  assert n == 1 and cells['kept', (5.0, 10.0)][1] == 0
