from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from bench.true_brackets import joined
from bench.true_distribution import score_halves
from jaxplan.data.redraws import Redraws


class _Batch(NamedTuple):    # the one field the scoring reads
  agents_valid: jnp.ndarray


def _red(future):
  s, j, a, t = future.shape[:4]
  return Redraws(index=np.arange(s), future=future, future_valid=np.ones((s, j, a, t), bool),
                 history=np.zeros((s, a, 1, 5)))


def test_the_samples_first_half_is_scored_against_the_truths_second_half():
  """1 window, 4 draws, 3 agents (the EV, left out, and two others): the samples kind's draws
  0-1 equal the truth kind's draws 2-3, so the pairing scores coverage = precision = 1; the
  other halves are 50 m off and must not take part. Shifted 3 m (beyond the 2 m threshold),
  both fall to 0."""
  rng = np.random.default_rng(0)
  x = rng.normal(size=(1, 2, 3, 4, 5)).astype(np.float32)
  far = x + 50.0
  samples = _red(np.concatenate([x, far], 1))
  truth = _red(np.concatenate([far, x], 1))
  batch = _Batch(jnp.ones((1, 3, 2), bool))
  fn = score_halves
  red = joined(samples, truth, 2)
  np.testing.assert_array_equal(red.future[:, :2], x)
  np.testing.assert_array_equal(red.future[:, 2:], x)
  out = fn(batch, jnp.asarray(red.future), jnp.asarray(red.future_valid), None)
  assert float(out['coverage'][0]) == 1.0 and float(out['precision'][0]) == 1.0
  shifted = joined(samples, _red(np.concatenate([far, x + 3.0], 1)), 2)
  out = fn(batch, jnp.asarray(shifted.future), jnp.asarray(shifted.future_valid), None)
  assert float(out['coverage'][0]) == 0.0 and float(out['precision'][0]) == 0.0
