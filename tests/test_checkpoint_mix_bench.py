"""bench/checkpoint_mix.py's mix: the predictor's groups interpolated, the planner's kept."""
import jax.numpy as jnp
import numpy as np
import pytest

from bench.checkpoint_mix import mix_predictor


def test_mix_interpolates_the_predictor_and_keeps_the_planner_of_the_end():
  pre = {'encoder': {'w': jnp.array([1.0, 2.0])}, 'denoiser': jnp.array([[4.0]]),
         'controls': {'b': jnp.array([10.0])}, 'weights': jnp.array([7.0])}
  end = {'encoder': {'w': jnp.array([3.0, -2.0])}, 'denoiser': jnp.array([[0.0]]),
         'controls': {'b': jnp.array([20.0])}, 'weights': jnp.array([9.0])}
  out = mix_predictor(pre, end, 0.25)
  np.testing.assert_allclose(out['encoder']['w'], [0.25 * 1 + 0.75 * 3, 0.25 * 2 - 0.75 * 2])
  np.testing.assert_allclose(out['denoiser'], [[1.0]])
  np.testing.assert_array_equal(out['controls']['b'], [20.0])     # the end's, at any alpha
  np.testing.assert_array_equal(out['weights'], [9.0])
  np.testing.assert_array_equal(mix_predictor(pre, end, 1.0)['encoder']['w'], [1.0, 2.0])
  np.testing.assert_array_equal(mix_predictor(pre, end, 0.0)['denoiser'], [[0.0]])


def test_a_tree_without_planner_groups_is_refused():
  with pytest.raises(ValueError, match='mix_predictor: no planner group'):
    mix_predictor({'encoder': jnp.ones(2)}, {'encoder': jnp.zeros(2)}, 0.5)
