"""The GameFormer baseline through the project's machinery: its rows plan what they say, the
joint stage trains it with its own loss, and the configs refuse what it cannot do."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.eval import baselines
from jaxplan.eval.run import resolve
from jaxplan.model import PlanningModel
from jaxplan.train import step as step_lib
from jaxplan.train.config_check import ConfigError, check_config
from tests.helpers import rounding_spread


def _gf_config(tiny):
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.predictor.kind = 'gameformer'
  cfg.predictor.gameformer.levels = 1
  cfg.predictor.gameformer.modes = 2
  cfg.eval.num_samples = 2
  return cfg


@pytest.fixture(scope='module')
def gf(tiny):
  cfg = _gf_config(tiny)
  model, params = PlanningModel.create(cfg, tiny['batch'], jax.random.key(1))
  return cfg, model, params


def test_rows_plan_against_the_most_likely_mode(tiny, gf):
  cfg, model, params = gf
  batch = tiny['batch']
  key = jax.random.key(0)
  assert baselines.primary_method(model) == 'gameformer'
  assert baselines.primary_method(tiny['model']) == 'ours'
  run = lambda name, m: baselines.jitted_method(model, baselines.METHODS[name], m, 1)(
      params, batch, key)
  top = run('gameformer', 2)
  # by hand: the modes by joint score, the planner against the first from its EV's controls
  # (one program: run eagerly, every primitive of the encoder compiled on its own)
  @jax.jit
  def by_hand(p):
    actions = model.net.sample(p, model.net.encode(p, batch), None, num_samples=2)
    u0 = model.net.initial_controls(p, actions[:, 0, 0])
    res, states = model.plan(p, batch, actions[:, :1], model.test, u0=u0)
    return res, u0, actions, states
  ref, u0, actions, states = by_hand(params)
  # two programs computing the same plan: the inputs agree to float32 rounding; the plan to 1 cm
  # plus 10x how far the planner moves it when its inputs change by rounding (the untrained
  # GameFormer's modes give costs ~1e7, whose Gauss-Newton steps amplify rounding to ~1 cm)
  np.testing.assert_allclose(top.init, u0, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(top.predictions[:, :1], states, rtol=1e-4, atol=1e-4)
  spread = rounding_spread(lambda a, u: model.plan(params, batch, a, model.test, u0=u)[0].states,
                           (actions[:, :1], u0))
  tol = 1e-2 + 10 * spread
  np.testing.assert_allclose(top.plan, ref.states, rtol=0, atol=tol)
  assert top.predictions.shape[1] == 2 and np.all(np.isfinite(top.plan))
  # all modes under CVaR: with one mode asked for, the same problem as the top-mode row
  one = run('gameformer_modes', 1)
  np.testing.assert_allclose(one.plan, ref.states, rtol=0, atol=tol)


def test_joint_stage_keeps_gameformers_own_loss(tiny, gf):
  cfg, model, params = gf
  batch = tiny['batch']
  lw = dict(prediction=1.0, cost=1.0, planning=1.0, denoise=1.0)
  key = jax.random.key(3)
  loss, metrics = jax.jit(lambda p: step_lib.joint_loss(model, p, batch, key, lw,
                                                        cost_scale=1e-3))(params)
  own, _ = jax.jit(lambda p: model.net.loss(p, batch))(params)
  assert np.isfinite(float(loss))
  np.testing.assert_allclose(metrics['denoise_loss'], own, rtol=1e-4)


def test_configs_refuse_what_a_gameformer_cannot_do(tiny, gf):
  cfg, _, _ = gf
  with pytest.raises(ValueError, match='predictor.kind=gameformer'):
    resolve(cfg, tiny['model'], 'gameformer')
  bad = cfg.copy_and_resolve_references()
  bad.eval.num_samples = 3
  with pytest.raises(ConfigError, match='eval.num_samples.*2 joint modes'):
    check_config(bad, num_devices=1)
  check_config(cfg, num_devices=1)
