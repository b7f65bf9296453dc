import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxplan.train import state as state_lib
from jaxplan.train.step import (PLANNER_GROUPS, joint_loss, make_train_step, pretrain_loss,
                               scale_predictor_updates)

GROUPS = ('encoder', 'denoiser', 'controls', 'weights')
LW = {'prediction': 1.0, 'cost': 1.0, 'planning': 1.0, 'denoise': 1.0}


def _group_norms(grads):
  return {g: float(optax.tree.norm(grads[g])) for g in GROUPS}


@pytest.fixture(scope='module')
def joint_step(tiny):
  return jax.jit(make_train_step(tiny['model'], tiny['tx'], 'joint', LW, 1e-3))


@pytest.fixture(scope='module')
def pretrain_value(tiny):
  """pretrain_value(params, batch, key, ev_only) -> the pre-training loss (one compile each)."""
  m = tiny['model']
  return jax.jit(lambda p, b, k, ev_only: pretrain_loss(m, p, b, k, ev_only=ev_only)[0],
                 static_argnums=3)


def test_pretrain_gradients_only_reach_the_predictor(tiny):
  m, p, b = tiny['model'], tiny['params'], tiny['batch']
  g = jax.jit(jax.grad(lambda p: pretrain_loss(m, p, b, jax.random.key(1))[0]))(p)
  norms = _group_norms(g)
  assert norms['encoder'] > 0 and norms['denoiser'] > 0
  assert norms['controls'] == 0 and norms['weights'] == 0


def test_ev_only_pretraining_ignores_the_surrounding_agents_futures(tiny, pretrain_value):
  p, b = tiny['params'], tiny['batch']
  loss = lambda b, ev_only: pretrain_value(p, b, jax.random.key(1), ev_only)
  moved_agents = b.replace(future=b.future.at[:, 1:, :, :2].add(5.0))
  moved_ev = b.replace(future=b.future.at[:, 0, :, :2].add(5.0))
  base = float(loss(b, True))
  assert float(loss(moved_agents, True)) == pytest.approx(base, rel=1e-6)
  assert abs(float(loss(moved_ev, True)) - base) > 1e-3
  assert abs(float(loss(moved_agents, False)) - float(loss(b, False))) > 1e-3


def test_joint_steps_change_cost_weights_and_are_deterministic(tiny, joint_step):
  m = tiny['model']
  s0 = state_lib.create(tiny['params'], tiny['tx'], seed=3)
  w0 = {k: float(v) for k, v in m.weights(s0.params).items()}
  s = s0
  for _ in range(3):
    s, metrics = joint_step(s, tiny['batch'])
    assert np.isfinite(float(metrics['loss']))
  assert set(metrics) >= {'prediction_loss', 'cost_loss', 'planning_loss', 'denoise_loss'}
  assert int(s.step) == 3
  w1 = {k: float(v) for k, v in m.weights(s.params).items()}
  assert any(abs(w1[k] - w0[k]) > 1e-6 for k in w0 if k not in ('safety', 'red_light'))
  assert w1['safety'] == w0['safety'] == 10.0                 # the collision weight is fixed
  # learned weights stay a softmax share of their scales: sum_i w_i / scale_i == 7
  scale = dict(m.net.cfg.weight_scale)
  np.testing.assert_allclose(sum(w1[k] / scale[k] for k in scale), 7.0, rtol=1e-5)
  # same state and batch -> bit-identical step (what exact resume rests on)
  a, _ = joint_step(s0, tiny['batch'])
  b, _ = joint_step(s0, tiny['batch'])
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_learning_rate_schedule_warmup_and_cosine(tiny):
  cfg = tiny['cfg'].train
  f = state_lib.learning_rate_schedule(cfg, 100)
  peak = cfg.learning_rate
  np.testing.assert_allclose(float(f(0)), 0.0, atol=1e-12)
  np.testing.assert_allclose(float(f(cfg.warmup_steps)), peak, rtol=1e-6)
  np.testing.assert_allclose(float(f(100)), peak * cfg.end_lr_factor, rtol=1e-5)
  mid = cfg.warmup_steps + (100 - cfg.warmup_steps) / 2
  np.testing.assert_allclose(float(f(int(mid))), peak * (1 + cfg.end_lr_factor) / 2, rtol=2e-2)


def _schedule_cfg(tiny, joint_lr):
  cfg = tiny['cfg'].copy_and_resolve_references().train
  cfg.learning_rate, cfg.warmup_steps, cfg.end_lr_factor = 1e-3, 10, 0.05
  cfg.joint_learning_rate, cfg.joint_warmup_steps = joint_lr, 5
  return cfg


def test_the_joint_stage_can_run_on_its_own_schedule(tiny):
  one = state_lib.learning_rate_schedule(_schedule_cfg(tiny, 0.0), 100)
  # 0: the joint stage goes on down the one cosine, whatever pretrain_steps is
  same = state_lib.learning_rate_schedule(_schedule_cfg(tiny, 0.0), 100, 60)
  own = state_lib.learning_rate_schedule(_schedule_cfg(tiny, 4e-4), 100, 60)
  for k in range(101):
    np.testing.assert_allclose(float(same(k)), float(one(k)), rtol=1e-6, atol=1e-12)
  for k in range(60):        # the pre-training's schedule is unchanged
    np.testing.assert_allclose(float(own(k)), float(one(k)), rtol=1e-6, atol=1e-12)
  # the joint stage (steps 60..100): warm-up 60 -> 65 from 0 to 4e-4, then a cosine to 5 % of it
  np.testing.assert_allclose(float(own(60)), 0.0, atol=1e-12)
  np.testing.assert_allclose(float(own(62)), 4e-4 * 2 / 5, rtol=1e-5)
  np.testing.assert_allclose(float(own(65)), 4e-4, rtol=1e-5)
  mid = 4e-4 * (1 + 0.05) / 2                       # half-way down: cos(pi / 2) = 0
  np.testing.assert_allclose(float(own(65 + 35 / 2)), mid, rtol=1e-5)
  np.testing.assert_allclose(float(own(100)), 4e-4 * 0.05, rtol=1e-5)
  # no joint stage: nothing to restart
  none = state_lib.learning_rate_schedule(_schedule_cfg(tiny, 4e-4), 100, 100)
  np.testing.assert_allclose(float(none(80)), float(one(80)), rtol=1e-6)


def test_the_optimizer_applies_the_joint_schedule(tiny):
  """Adam on a constant gradient of 1 moves a parameter by -lr_t * (1 / (1 + eps)) at every
  step (both bias-corrected moments are 1): the updates read the schedule back."""
  cfg = _schedule_cfg(tiny, 4e-4)
  tx = state_lib.make_optimizer(cfg, 100, 60)
  params = {'w': jnp.zeros(3)}
  opt = tx.init(params)
  f = state_lib.learning_rate_schedule(cfg, 100, 60)
  for k in range(70):
    upd, opt = tx.update({'w': jnp.ones(3)}, opt, params)
    np.testing.assert_allclose(np.asarray(upd['w']), -float(f(k)) / (1 + 1e-8), rtol=1e-4,
                               atol=1e-12)


def test_step_key_depends_on_step_only():
  s = state_lib.TrainState(step=jnp.int32(5), params={}, opt_state=(), key=jax.random.key_data(
      jax.random.key(1)))
  k1 = jax.random.key_data(state_lib.step_key(s))
  k2 = jax.random.key_data(state_lib.step_key(s.replace(step=jnp.int32(6))))
  k3 = jax.random.key_data(state_lib.step_key(s))
  assert not np.array_equal(k1, k2) and np.array_equal(k1, k3)


def test_the_fixed_weights_come_from_the_planner_config(tiny):
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.planner.fixed_weights.safety = 50.0
  from jaxplan.model import PlanningModel
  model, params = PlanningModel.create(cfg, tiny['batch'], jax.random.key(0))
  assert float(model.weights(params)['safety']) == 50.0
  assert float(tiny['model'].weights(tiny['params'])['safety']) == 10.0


def _planner_only(tiny, **options):
  """(loss, grads) of the joint loss with the planner's losses alone (prediction and denoising
  weights 0) and no planner gradient into the predicted agents."""
  m, b = tiny['model'], tiny['batch']
  planner_only = {'prediction': 0.0, 'cost': 1.0, 'planning': 1.0, 'denoise': 0.0}
  return jax.jit(jax.value_and_grad(lambda p: joint_loss(
      m, p, b, jax.random.key(1), planner_only, 1e-3, planner_grad_to_agents=False,
      **options)[0]))(tiny['params'])


def test_planner_gradients_reach_every_group_and_can_be_cut_from_the_predictor(tiny):
  """Through the planner's losses alone every parameter group gets a gradient (the predictor
  via the EV's actions); with those cut, the predictor gets none from the planner."""
  cut = _group_norms(_planner_only(tiny, planner_grad_to_ev=False)[1])
  through = _group_norms(_planner_only(tiny, planner_grad_to_ev=True)[1])
  assert cut['encoder'] == 0 and cut['denoiser'] == 0              # planner losses stop there
  assert cut['controls'] > 0 and cut['weights'] > 0                # ... but still train these
  assert all(np.isfinite(v) and v > 0 for v in through.values()), through   # EV's actions


def test_the_planner_gradient_into_the_predictor_can_be_scaled(tiny):
  """planner_grad_scale s multiplies the planner's gradient on the predictor's groups by s
  (one linear factor on the backward pass; rtol 1e-4: float32 rounding of two compiled programs
  through the tiny planner's few iterations) and leaves the control MLP's, the cost weights'
  and the loss itself alone."""
  (v1, g1), (v4, g4) = _planner_only(tiny), _planner_only(tiny, planner_grad_scale=0.25)
  # the forward is unchanged (two compiled programs: equal up to float32 rounding)
  np.testing.assert_allclose(np.asarray(v1), np.asarray(v4), rtol=1e-5)
  full, quarter = _group_norms(g1), _group_norms(g4)
  for group in ('encoder', 'denoiser'):
    np.testing.assert_allclose(quarter[group], 0.25 * full[group], rtol=1e-4)
  for group in ('controls', 'weights'):
    np.testing.assert_allclose(quarter[group], full[group], rtol=1e-4)


def test_the_predictor_updates_are_scaled_and_the_planners_are_not(tiny):
  """scale_predictor_updates on the model's own parameter tree: every predictor group times
  the factor, the control MLP and the cost weights as they were; a tree without the planner's
  groups is refused (it would scale everything)."""
  p = tiny['params']
  out = scale_predictor_updates(p, 0.25)
  assert jax.tree.structure(out) == jax.tree.structure(p)
  for g in GROUPS:
    for a, b in zip(jax.tree.leaves(p[g]), jax.tree.leaves(out[g])):
      np.testing.assert_array_equal(np.asarray(b), np.asarray(a) * (
          1.0 if g in PLANNER_GROUPS else np.float32(0.25)))
  assert scale_predictor_updates(p, 1.0) is p
  with pytest.raises(ValueError, match='planner group'):
    scale_predictor_updates({'encoder': jnp.ones(2)}, 0.5)


def test_the_joint_step_scales_the_predictors_learning_rate(tiny, joint_step):
  """One joint step with predictor_lr_scale 0.25 from the same state: the predictor's groups
  move a quarter as far as at 1, the planner's parts as far (the same gradients and Adam
  moments in both programs; rtol 1e-4 for two compiled programs), and the optimiser's state
  is the same."""
  # from the state after one step: the warm-up's rate at the optimiser's count 0 is 0
  s0, _ = joint_step(state_lib.create(tiny['params'], tiny['tx'], seed=3), tiny['batch'])
  quarter_step = jax.jit(make_train_step(tiny['model'], tiny['tx'], 'joint', LW, 1e-3,
                                         predictor_lr_scale=0.25))
  full, _ = joint_step(s0, tiny['batch'])
  quarter, _ = quarter_step(s0, tiny['batch'])
  for g in GROUPS:
    f = 1.0 if g in PLANNER_GROUPS else 0.25
    d1 = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), full.params[g], s0.params[g])
    dq = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), quarter.params[g],
                      s0.params[g])
    n1, nq = optax.tree.norm(d1), optax.tree.norm(dq)
    assert float(n1) > 0, g
    np.testing.assert_allclose(float(nq), f * float(n1), rtol=1e-4, err_msg=g)
  for a, b in zip(jax.tree.leaves(full.opt_state), jax.tree.leaves(quarter.opt_state)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-12)


def test_future_at_invalid_steps_reaches_neither_the_loss_nor_the_denoiser(tiny, pretrain_value):
  """Agents appear and vanish in real logs: whatever the padded future holds at invalid steps
  must not change the DDPM targets x0, the noisy tokens built from them, or either loss."""
  m, p, b = tiny['model'], tiny['params'], tiny['batch']
  fv = np.array(b.future_valid)
  fv[:, 1, 20:] = False                                      # agent 1 vanishes at step 20
  fv[:, 2, :5] = False                                       # agent 2 appears at step 5
  b = b.replace(future_valid=jnp.asarray(fv))
  garbage = np.array(b.future)
  garbage[~fv] = 1e3 * np.random.default_rng(0).normal(size=garbage[~fv].shape)
  g = b.replace(future=jnp.asarray(garbage))
  x0_b, mask_b = m.net.targets(b)
  x0_g, mask_g = m.net.targets(g)
  np.testing.assert_array_equal(mask_b, mask_g)
  np.testing.assert_array_equal(x0_b, x0_g)                  # x0, hence x_k, is the same
  assert not np.asarray(mask_b)[:, 2, :6].any() and np.asarray(mask_b)[:, 2, 6].any()
  key = jax.random.key(3)
  assert float(pretrain_value(p, b, key, False)) == float(pretrain_value(p, g, key, False))
  from jaxplan.train import losses
  pred = b.future + 0.5
  assert float(losses.prediction_loss(pred, b.future, b.future_valid, b.agents_valid)) == \
      float(losses.prediction_loss(pred, g.future, g.future_valid, g.agents_valid))


def test_learn_weights_false_trains_with_constant_weights(tiny):
  """Table V's "no learnable cost function" is a model trained with constant weights: the
  planner sees config.planner.default_weights (+ the fixed ones) in training and evaluation."""
  from jaxplan.model import PlanningModel
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.train.learn_weights = False
  model, params = PlanningModel.create(cfg, tiny['batch'], jax.random.key(0))
  want = {**dict(cfg.planner.default_weights), **dict(cfg.planner.fixed_weights)}
  got = {k: float(v) for k, v in model.weights(params).items()}
  assert got == {k: want[k] for k in got} and set(got) == set(cfg.planner.terms)
  learned = {k: float(v) for k, v in tiny['model'].weights(tiny['params']).items()}
  # a learned-weight model at init differs from the defaults only by the MLP's random start
  assert learned != got
  # the planner's weights do not depend on the parameters: the weight MLP gets no gradient
  g = jax.grad(lambda p: sum(model.weights(p).values()))(params)
  assert _group_norms(g)['weights'] == 0
  g = jax.grad(lambda p: sum(tiny['model'].weights(p).values()))(tiny['params'])
  assert _group_norms(g)['weights'] > 0


def test_a_non_finite_step_stops_the_run_naming_its_terms():
  from jaxplan.train.loop import NonFiniteError, check_finite
  check_finite(3, {'loss': np.float32(1.0), 'grad_norm': np.float32(2.0)})
  with pytest.raises(NonFiniteError, match='step 7: non-finite.*denoise_loss nan'):
    check_finite(7, {'loss': np.float32(np.nan), 'grad_norm': np.float32(1.0),
                     'denoise_loss': np.float32(np.nan)})
  with pytest.raises(NonFiniteError, match=r'step 2: .*batch came from x.npz: samples \[1\]'):
    check_finite(2, {'loss': np.float32(1.0), 'grad_norm': np.float32(np.inf)},
                 lambda step: [f'x.npz: samples [{step - 1}]'])


def test_moving_average_of_the_weights_follows_the_parameters_and_is_what_gets_evaluated():
  """train.ema_decay > 0: after every step ema <- d_k ema + (1 - d_k) params_k with
  d_k = min(decay, (1 + k) / (10 + k)) (numpy recursion over the parameters the steps produced);
  the parameters themselves are those of a step without an average; eval_params picks the
  average. A quadratic loss stands in for the network (only the step's wiring is tested)."""
  from types import SimpleNamespace
  target = {'a': jnp.arange(3.0), 'b': {'c': jnp.full((2, 2), -1.0)}}
  net = SimpleNamespace(loss=lambda p, b, k: (sum(jnp.sum((x - y) ** 2) for x, y in zip(
      jax.tree.leaves(p), jax.tree.leaves(target))), {}))
  model = SimpleNamespace(net=net)
  params = jax.tree.map(jnp.zeros_like, target)
  tx = optax.sgd(0.1)
  decay = 0.5
  with_ema = jax.jit(make_train_step(model, tx, 'pretrain', ema_decay=decay))
  plain = jax.jit(make_train_step(model, tx, 'pretrain'))
  s, s0 = state_lib.create(params, tx, 0, ema=True), state_lib.create(params, tx, 0)
  assert s0.ema is None and state_lib.eval_params(s0) is s0.params
  ref = [np.zeros(3), np.zeros((2, 2))]
  for k in range(4):
    s, _ = with_ema(s, None)
    s0, _ = plain(s0, None)
    d = min(decay, (1 + k) / (10 + k))
    ref = [d * e + (1 - d) * np.asarray(p) for e, p in zip(ref, jax.tree.leaves(s.params))]
    for x, y in zip(jax.tree.leaves(s.params), jax.tree.leaves(s0.params)):
      np.testing.assert_allclose(x, y, rtol=1e-6)
    for x, y in zip(jax.tree.leaves(s.ema), ref):
      np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
  assert state_lib.eval_params(s) is s.ema
  assert np.abs(np.asarray(s.ema['a']) - np.asarray(s.params['a'])).max() > 1e-3   # it lags
  with pytest.raises(ValueError, match='ema_decay'):
    jax.jit(make_train_step(model, tx, 'pretrain'))(state_lib.create(params, tx, 0, ema=True),
                                                    None)


def test_energy_joint_stage_scores_all_samples(tiny):
  """joint_samples = 3, prediction_score = 'energy', joint_sample_steps = 2: L_pred is the
  energy score of the three samples the predictor draws by 2 DDIM steps (from the first half of
  the step's key). (Forward
  only: the gradient path is the M = 1 one tested above; the energy score's gradient at
  coinciding samples is checked in test_losses.py.)"""
  from jaxplan import diffusion
  from jaxplan.train import losses
  m, p, b = tiny['model'], tiny['params'], tiny['batch']
  key = jax.random.key(4)

  @jax.jit
  def both(p):
    _, metrics = joint_loss(m, p, b, key, LW, 1e-3, joint_samples=3, prediction_score='energy',
                            joint_sample_steps=2)
    enc = m.net.encode(p, b)
    actions = m.net.sample(p, enc, jax.random.split(key)[0], num_samples=3, num_steps=2)
    states = diffusion.actions_to_states(enc.current[:, None], actions)
    return metrics, losses.energy_prediction_loss(states, b.future, b.future_valid,
                                                  b.agents_valid)
  metrics, want = both(p)
  assert np.isfinite(float(metrics['loss']))
  np.testing.assert_allclose(float(metrics['prediction_loss']), float(want), rtol=1e-4)
  with pytest.raises(ValueError, match='prediction_score'):
    joint_loss(m, p, b, key, LW, 1e-3, prediction_score='l2')
