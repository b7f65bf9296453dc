"""Distribution metrics (samples vs true draws of the future) on hand-solved cases and against
a brute-force numpy energy score."""
import itertools

import jax
import numpy as np
import pytest

from jaxplan.eval import distribution as D

T = 5


def _line(end_xy):
  """A straight trajectory from the origin to end_xy: [T, 2]."""
  return np.linspace(0, 1, T + 1)[1:, None] * np.asarray(end_xy, np.float64)[None]


def _set(ends_per_agent):
  """ends_per_agent: list over agents of list over members of (x, y) -> [1, K, N, T, 2]."""
  k = len(ends_per_agent[0])
  out = np.zeros((1, k, len(ends_per_agent), T, 2), np.float32)
  for n, ends in enumerate(ends_per_agent):
    for i, e in enumerate(ends):
      out[0, i, n] = _line(e)
  return out


@pytest.fixture(scope='module')
def metrics_fn():
  return jax.jit(D.distribution_metrics)


# True future: agent 0 turns left or right (two modes, 2 draws each), agent 1 is determined.
DRAWS = _set([[(20, 5), (20, 5.2), (20, -5), (20, -5.2)], [(10, 0)] * 4])
VALID = np.ones(DRAWS.shape[:-1], bool)


def _values(fn, samples, draws=DRAWS, valid=VALID):
  out = fn(samples, draws, valid)
  return {k: float(v[0][0]) for k, v in out.items()}, {k: bool(v[1][0]) for k, v in out.items()}


def test_samples_equal_to_the_draws_cover_everything_and_match_the_spread(metrics_fn):
  v, ok = _values(metrics_fn, DRAWS)
  assert all(ok.values())
  assert v['coverage'] == 1.0 and v['precision'] == 1.0
  assert v['diversity_samples'] == pytest.approx(v['diversity_true'], rel=1e-6)
  # agent 0's 12 ordered pairs of endpoints: mean distance 6.87 m (agent 1's is 0)
  assert v['diversity_true'] == pytest.approx((2 * 10.0 + 4 * 10.2 + 2 * 10.4 + 4 * 0.2) / 12,
                                              rel=1e-5)
  assert D.diversity_ratio(v) == pytest.approx(1.0, rel=1e-6)


def test_a_collapsed_set_misses_a_mode_and_an_invented_mode_loses_precision(metrics_fn):
  collapsed = _set([[(20, 5)] * 4, [(10, 0)] * 4])
  v, _ = _values(metrics_fn, collapsed)
  assert v['coverage'] == pytest.approx(6 / 8)         # agent 0's two right-turn draws missed
  assert v['precision'] == 1.0                          # ... but nothing invented
  assert v['diversity_samples'] == pytest.approx(0.0, abs=1e-6)
  invented = _set([[(20, 5), (20, -5), (40, 0), (40, 0)], [(10, 0)] * 4])
  w, _ = _values(metrics_fn, invented)
  assert w['coverage'] == 1.0
  assert w['precision'] == pytest.approx(6 / 8)        # two of agent 0's samples are nowhere
  # the proper score ranks the true set first
  exact, _ = _values(metrics_fn, DRAWS)
  assert exact['energy_score'] < v['energy_score'] and exact['energy_score'] < w['energy_score']


def test_energy_score_hand_cases(metrics_fn):
  one = np.zeros((1, 1, 1, T, 2), np.float32)
  one[..., 1] = 3.0                                     # 3 m to the side at every step
  zero = np.zeros_like(one)
  ok = np.ones(zero.shape[:-1], bool)
  assert float(metrics_fn(one, zero, ok)['energy_score'][0][0]) == pytest.approx(3.0, rel=1e-5)
  # two samples at +-d, the truth at 0: E|X - y| = d, E|X - X'| = (0 + 2d + 2d + 0) / 4 = d
  pm = np.concatenate([one, -one], 1)
  assert float(metrics_fn(pm, zero, ok)['energy_score'][0][0]) == pytest.approx(1.5, rel=1e-5)


def _energy_numpy(samples, draws, valid):
  b, m, n = samples.shape[:3]
  out = np.zeros(b)
  for s in range(b):
    scores = []
    for a in range(n):
      mask = valid[s, :, a].all(0)
      if not mask.any():
        continue
      rms = lambda p, q: np.sqrt(np.mean(np.sum((p[mask] - q[mask]) ** 2, -1)))
      e1 = np.mean([rms(x, y) for x in samples[s, :, a] for y in draws[s, :, a]])
      e2 = np.mean([rms(x, y) for x, y in itertools.product(samples[s, :, a], repeat=2)])
      scores.append(e1 - 0.5 * e2)
    out[s] = np.mean(scores) if scores else 0.0
  return out


def test_energy_score_matches_numpy_and_masks_hide_what_they_should(metrics_fn):
  rng = np.random.default_rng(0)
  samples = rng.normal(size=(2, 3, 4, T, 2)).astype(np.float32) * 3
  draws = rng.normal(size=(2, 6, 4, T, 2)).astype(np.float32) * 3
  valid = rng.random((2, 6, 4, T)) > 0.15
  valid[1, :, 2] = False                               # an agent never valid: not scored
  got = metrics_fn(samples, draws, valid)
  np.testing.assert_allclose(np.asarray(got['energy_score'][0]),
                             _energy_numpy(samples, draws, valid), rtol=1e-5)
  # values where the masks say invalid never matter
  noisy = draws.copy()
  noisy[~valid] = 1e4
  again = metrics_fn(samples, noisy, valid)
  for k in ('energy_score', 'coverage', 'precision'):
    np.testing.assert_allclose(np.asarray(again[k][0]), np.asarray(got[k][0]), rtol=1e-6)
  # a scene with no valid agent has nothing to score
  none = metrics_fn(samples, draws, np.zeros_like(valid))
  assert not np.asarray(none['energy_score'][1]).any()
  assert not np.asarray(none['coverage'][1]).any()
