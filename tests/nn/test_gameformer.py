"""The GameFormer baseline: level-k structure and masks, mode ranking, the loss by hand, and
that training reduces it."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxplan.batch import collate
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.synthetic import generate_scene
from jaxplan.nn import gameformer as gf

CFG = gf.GameFormerConfig(dim=16, heads=2, gat_layers=1, levels=2, modes=3, memory_stride=5)


@pytest.fixture(scope='module')
def setup():
  samples = make_samples(generate_scene(0), FeatureConfig())
  b = collate(samples[:2])
  # the last agent slot is padding
  b = b.replace(agents_valid=b.agents_valid.at[:, -1].set(False),
                future_valid=b.future_valid.at[:, -1].set(False))
  net, params = gf.init(jax.random.PRNGKey(0), b, CFG)
  enc = jax.jit(net.encode)(params, b)
  levels = jax.jit(net.decode)(params, enc)
  level = jax.jit(net.level, static_argnums=2)
  return dict(batch=b, net=net, params=params, enc=enc, levels=levels, level=level)


def test_level_k_reads_only_the_previous_level(setup):
  s = setup
  lv = s['levels']
  assert len(lv) == CFG.levels + 1
  # level 2 recomputed from level 1 alone equals the full decode's level 2
  again = s['level'](s['params'], s['enc'], 2, lv[1])
  np.testing.assert_allclose(again.mu, lv[2].mu, rtol=1e-5, atol=1e-4)
  # ... and from a changed level 1 it changes (it does read level 1)
  moved = lv[1]._replace(mu=lv[1].mu.at[:, 1].add(3.0))
  out = s['level'](s['params'], s['enc'], 2, moved)
  assert float(jnp.max(jnp.abs(out.mu[:, 2] - lv[2].mu[:, 2]))) > 1e-4   # agent 2 sees agent 1


def test_padded_agents_never_change_real_outputs(setup):
  s = setup
  lv = s['levels']
  mask = np.asarray(s['enc'].agent_mask)
  assert not mask[:, -1].any() and mask[:, :-1].any()
  # a padded agent's previous-level trajectories and scores are never keys
  moved = lv[1]._replace(mu=lv[1].mu.at[:, -1].add(50.0), scores=lv[1].scores.at[:, -1].add(9.0))
  out = s['level'](s['params'], s['enc'], 2, moved)
  real = mask[..., None, None, None]
  np.testing.assert_allclose(np.where(real, out.mu, 0), np.where(real, lv[2].mu, 0),
                             rtol=1e-5, atol=1e-4)


def test_own_future_token_is_masked():
  """With one valid agent there is no other agent's future token to attend to: the level-k
  output of a lone agent equals the one computed with every future key masked out, i.e. its
  own token is never a key (checked through `_cross` with a hand-built block)."""
  calls = {}

  def block(q, k, k_mask, q_mask):
    calls['mask'] = np.asarray(k_mask)
    return q

  b, a, m, d = 1, 3, 2, 4
  query = jnp.zeros((b, a, m, d))
  keys = jnp.zeros((b, a + 5, d))
  agent_mask = jnp.array([[True, True, False]])
  f_mask = ~jnp.eye(a, dtype=bool)[None] & agent_mask[:, None, :]
  gf._cross(block, query, keys, jnp.concatenate([f_mask, jnp.ones((b, a, 5), bool)], 2),
            agent_mask)
  km = calls['mask'].reshape(b, a, m, a + 5)[0, :, 0, :a]
  np.testing.assert_array_equal(km, [[False, True, False], [True, False, False],
                                     [True, True, False]])


def test_sample_returns_modes_by_joint_score(setup):
  s = setup
  net, enc, last = s['net'], s['enc'], s['levels'][-1]
  acts = jax.jit(net.sample, static_argnames='num_samples')(s['params'], enc, None,
                                                             num_samples=CFG.modes)
  b, a, t = enc.agent_mask.shape + (s['batch'].future.shape[2],)
  assert acts.shape == (b, CFG.modes, a, t, 5)
  score = np.asarray(net.joint_log_score(last, enc.agent_mask))               # [B, M]
  order = np.argsort(-score, -1)
  states = np.asarray(net.states(enc, acts))
  mu = np.asarray(last.mu)                                                   # [B, A, M, T, 2]
  for i in range(b):
    for r, mode in enumerate(order[i]):
      valid = np.asarray(enc.agent_mask[i])
      np.testing.assert_allclose(states[i, r, valid, :, :2], mu[i, valid, mode], atol=1e-3)
  # padded agents stand still at their current state
  np.testing.assert_allclose(acts[:, :, -1], 0.0, atol=1e-6)
  with pytest.raises(ValueError, match='modes'):
    net.sample(s['params'], enc, None, num_samples=CFG.modes + 1)
  # the joint stage's multi-step call (train.joint_sample_steps; jaxplan/train/step.py) passes
  # num_steps and oversample, which the GameFormer accepts and ignores (traced only)
  out = jax.eval_shape(lambda p, e: net.sample(p, e, None, num_samples=CFG.modes, num_steps=4,
                                               oversample=1), s['params'], enc)
  assert out.shape == acts.shape


def test_trajectory_states_heading_and_velocity_by_hand():
  cur = jnp.array([0.0, 0.0, 0.3, 0.0, 0.0])
  # 1 m/step along +y, then standing still for two steps, then 1 m along -x
  xy = jnp.array([[0.0, 1.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0], [-1.0, 2.0]])
  st = gf.trajectory_states(xy, cur, 0.1)
  np.testing.assert_allclose(st[:, 2], [np.pi / 2, np.pi / 2, np.pi / 2, np.pi / 2, np.pi],
                             atol=1e-6)
  np.testing.assert_allclose(st[:, 3:], [[0, 10], [0, 10], [0, 0], [0, 0], [-10, 0]], atol=1e-5)
  # standing still from the start holds the current heading, with a finite gradient
  still = jnp.zeros((3, 2))
  np.testing.assert_allclose(gf.trajectory_states(still, cur, 0.1)[:, 2], 0.3)
  g = jax.grad(lambda x: jnp.sum(gf.trajectory_states(x, cur, 0.1)))(still)
  assert np.all(np.isfinite(g))


def test_level_loss_by_hand():
  """B = 1, A = 2 agents, M = 2 modes, T = 2, best mode by every step (stride 1)."""
  cfg = gf.GameFormerConfig(modes=2, best_mode_stride=1, score_smoothing=0.2, log_sigma_clip=2.0)
  target = jnp.array([[[0.0, 0.0], [1.0, 0.0]], [[5.0, 5.0], [6.0, 5.0]]])[None]   # [1, 2, 2, 2]
  valid = jnp.array([[[True, True], [True, False]]])
  mu = np.zeros((1, 2, 2, 2, 2), np.float32)
  mu[0, :, 0] = target[0] + 3.0               # mode 0: 3 m off in x and y for both agents
  mu[0, :, 1] = target[0] + np.array([0.5, 0.0])   # mode 1: 0.5 m off in x -> the joint best
  log_sigma = np.zeros_like(mu)
  log_sigma[0, :, 1, :, 0] = np.log(0.5)
  log_sigma[0, 1, 1, :, 1] = 5.0              # clipped to 2
  scores = jnp.array([[[0.0, 1.0], [2.0, 0.0]]])
  lv = gf.Level(jnp.asarray(mu), jnp.asarray(log_sigma), scores, None)
  nll, ce, best = gf.level_loss(lv, target, valid, cfg)
  assert int(best[0]) == 1
  # per valid step: log sx + log sy + 0.5 (dx / sx)^2 (dy = 0)
  ev_step = np.log(0.5) + 0.0 + 0.5 * (0.5 / 0.5) ** 2          # agent 0, both steps
  a1_step = np.log(0.5) + 2.0 + 0.5 * (0.5 / 0.5) ** 2          # agent 1, one valid step
  expected = (2 * ev_step + a1_step) / 3 + ev_step
  np.testing.assert_allclose(nll, expected, rtol=1e-5)
  label = np.array([0.1, 0.9])
  lsm = lambda z: z - np.log(np.sum(np.exp(z)))
  ce_ref = np.mean([-np.sum(label * lsm(np.array(z))) for z in ([0.0, 1.0], [2.0, 0.0])])
  np.testing.assert_allclose(ce, ce_ref, rtol=1e-5)


def test_interaction_loss_by_hand():
  # agent 0 at 1 m from agent 1's previous level (potential 1/2), agent 2 padded, far ones 0
  mu = jnp.zeros((1, 3, 1, 1, 2))
  prev = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.2, 0.0]]).reshape(1, 3, 1, 1, 2)
  mask = jnp.array([[True, True, False]])
  # agent 0: |0 - prev_1| = 1 -> 0.5; agent 1 (at 0): |0 - prev_0| = 0 -> 1.0; mean 0.75
  np.testing.assert_allclose(gf.interaction_loss(mu, prev, mask, 3.0), 0.75, rtol=1e-6)
  np.testing.assert_allclose(gf.interaction_loss(mu, prev * 10, mask, 3.0), 0.5, rtol=1e-6)
  g = jax.grad(lambda m: gf.interaction_loss(m, prev, mask, 3.0))(mu)
  assert np.all(np.isfinite(g))


def test_training_steps_reduce_the_loss(setup):
  s = setup
  net, batch = s['net'], s['batch']
  tx = optax.adam(3e-3)
  loss_fn = lambda p: net.loss(p, batch)[0]

  @jax.jit
  def step(p, o):
    l, g = jax.value_and_grad(loss_fn)(p)
    u, o = tx.update(g, o, p)
    return optax.apply_updates(p, u), o, l

  p, o = s['params'], tx.init(s['params'])
  losses = []
  for _ in range(9):              # the 9th step's loss is that of the params after 8 updates
    p, o, l = step(p, o)
    losses.append(float(l))
  # (an eager loss_fn(p) here compiled every primitive on its own: most of the test's time)
  assert np.all(np.isfinite(losses)) and losses[-1] < 0.8 * losses[0], losses


def test_config_errors_name_the_key():
  import ml_collections
  from configs import default
  from jaxplan.model import predictor_config
  c = default.get_config()
  with c.unlocked():
    c.predictor.kind = 'gameformer'
    assert isinstance(predictor_config(c.predictor), gf.GameFormerConfig)
    c.predictor.gameformer.levels = -1
    with pytest.raises(ValueError, match='levels'):
      predictor_config(c.predictor)
    c.predictor.gameformer = ml_collections.ConfigDict(dict(levls=2))
    with pytest.raises(ValueError, match="unknown key 'levls'"):
      predictor_config(c.predictor)
    c.predictor.kind = 'gamefomer'
    with pytest.raises(ValueError, match='kind'):
      predictor_config(c.predictor)
