import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxplan import diffusion
from jaxplan.batch import collate
from jaxplan.ctrv import ctrv
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.synthetic import generate_scene
from jaxplan.nn.predictor import PredictorConfig, init
from jaxplan.planner import wrap_angle
from tests.helpers import jit_for_runtime

CFG = PredictorConfig(dim=32, heads=2, gat_layers=2, denoiser_layers=1, num_samples=4,
                      ddim_steps=5, memory_stride=4)


@pytest.fixture(scope='module')
def batch():
  samples = [s for seed in (0, 2) for s in make_samples(generate_scene(seed), FeatureConfig())]
  b = collate(samples[:4])
  # make padding explicit: last agent slot, last 8 lane nodes and the last crosswalk are padded
  return b.replace(agents_valid=b.agents_valid.at[:, -1].set(False),
                   future_valid=b.future_valid.at[:, -1].set(False),
                   lanes_valid=b.lanes_valid.at[:, -8:].set(False),
                   lane_edges=b.lane_edges.at[:, -8:, :].set(0).at[:, :, -8:].set(0),
                   crosswalks_valid=b.crosswalks_valid.at[:, -1].set(False),
                   local_lanes_valid=b.local_lanes_valid.at[:, -1].set(False))


FACTORIZED = dataclasses.replace(CFG, denoiser='factorized', steps_per_token=5)


@pytest.fixture(scope='module')
def nets(batch):
  """'graph' and 'vector': the two encoders with the joint denoiser; 'factorized': the graph
  encoder with the factorized denoiser."""
  out = {enc: init(jax.random.PRNGKey(0), batch, dataclasses.replace(CFG, encoder=enc))
         for enc in ('graph', 'vector', 'graph_relative', 'relative_occupancy')}
  out['factorized'] = init(jax.random.PRNGKey(0), batch, FACTORIZED)
  return out


@pytest.fixture(scope='module')
def jitted(nets):
  """Each net's encode / denoise / sample as one program each, shared by the tests below (op
  by op, every primitive compiles on its own: ~200 small compiles per test)."""
  return {enc: {name: jax.jit(getattr(net, name)) for name in ('encode', 'denoise', 'sample')}
          for enc, (net, _) in nets.items()}


def _perturb_padding(b, key):
  k = jax.random.split(key, 4)
  noise = lambda kk, x: x + 100.0 * jax.random.normal(kk, x.shape)
  agents = b.agents.at[:, -1].set(noise(k[0], b.agents[:, -1]))
  lanes = b.lanes.at[:, -8:].set(noise(k[1], b.lanes[:, -8:]))
  cws = b.crosswalks.at[:, -1].set(noise(k[2], b.crosswalks[:, -1]))
  local = b.local_lanes.at[:, -1].set(noise(k[3], b.local_lanes[:, -1]))
  edges = b.lane_edges.at[:, -8:, :5].set(1)       # edges from padded nodes to real ones
  return b.replace(agents=agents, lanes=lanes, crosswalks=cws, local_lanes=local,
                   agents_size=b.agents_size.at[:, -1].set(7.0), lane_edges=edges)


@pytest.mark.parametrize('enc', ['graph', 'vector', 'factorized', 'graph_relative',
                                 'relative_occupancy'])
def test_padding_never_changes_real_outputs(batch, nets, jitted, enc):
  _, params = nets[enc]
  fn = jitted[enc]
  pert = _perturb_padding(batch, jax.random.PRNGKey(1))
  e1 = fn['encode'](params, batch)
  e2 = fn['encode'](params, pert)
  real = np.asarray(e1.memory_mask)[:, None, :, None]                 # [B, 1, A * H', 1]
  for (k1, v1), (k2, v2) in zip(e1.memory, e2.memory):
    np.testing.assert_allclose(np.asarray(k1) * real, np.asarray(k2) * real, atol=1e-4)
    np.testing.assert_allclose(np.asarray(v1) * real, np.asarray(v2) * real, atol=1e-4)
  x = jax.random.normal(jax.random.PRNGKey(2), batch.future.shape)
  k = jnp.array([3, 50, 99, 0])
  d1 = fn['denoise'](params, e1, x, k)
  d2 = fn['denoise'](params, e2, x.at[:, -1].set(1e3), k)     # padded agent's noise changes too
  np.testing.assert_allclose(d1[:, :-1], d2[:, :-1], atol=1e-5)


def test_both_encoders_train_through_the_same_step(batch, nets):
  for enc, (net, params) in nets.items():
    loss, grads = jax.jit(jax.value_and_grad(lambda p: net.loss(p, batch, jax.random.PRNGKey(3))[0]))(params)
    assert np.isfinite(float(loss))
    norms = [float(np.linalg.norm(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads)]
    assert all(np.isfinite(norms)) and sum(n > 0 for n in norms) > 0.8 * len(norms), enc


def test_factorized_denoiser_is_causal_in_time_and_couples_the_agents(batch, nets, jitted):
  """Token j (steps 5j..5j+4) of every agent depends on no later step of any agent, and on the
  earlier steps of the other agents (the agent attention), not only on its own."""
  _, params = nets['factorized']
  fn = jitted['factorized']
  enc = fn['encode'](params, batch)
  x = jax.random.normal(jax.random.PRNGKey(2), batch.future.shape)
  k = jnp.array([3, 50, 99, 0])
  base = np.asarray(fn['denoise'](params, enc, x, k))
  later = np.asarray(fn['denoise'](params, enc, x.at[:, :, 20:].add(3.0), k))
  np.testing.assert_allclose(later[:, :, :20], base[:, :, :20], atol=1e-5)
  assert np.abs(later[:, :, 20:] - base[:, :, 20:]).max() > 1e-2       # later steps do change
  other = np.asarray(fn['denoise'](params, enc, x.at[:, 1, :10].add(3.0), k))
  assert np.abs(other[:, 0, :10] - base[:, 0, :10]).max() > 1e-3      # agent 1 -> agent 0


def test_skip_connection_adds_c_skip_times_the_input(batch, nets, jitted):
  """skip_connection: x0_hat = c_skip(k) x_k + F(x_k, k) with F the plain network (same
  params), c_skip = a sigma^2 / (a^2 sigma^2 + 1 - a^2): ~1 at k = 0, ~0 at k = K - 1."""
  from jaxplan import diffusion
  net, params = nets['graph']
  skip = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, skip_connection=True,
                                                          sigma_data=0.25))
  enc = jitted['graph']['encode'](params, batch)
  x = jax.random.normal(jax.random.PRNGKey(2), batch.future.shape)
  k = jnp.array([0, 50, 99, 10])
  got = np.asarray(jax.jit(skip.denoise)(params, enc, x, k))
  plain = np.asarray(jitted['graph']['denoise'](params, enc, x, k))
  ab = np.asarray(net.schedule.alpha_bar)[np.asarray(k)]
  c = np.sqrt(ab) * 0.0625 / (ab * 0.0625 + 1 - ab)
  assert c[0] > 0.98 and c[2] < 1e-3
  valid = np.asarray(enc.agent_mask)[:, :, None, None]
  np.testing.assert_allclose(got, (plain + c[:, None, None, None] * np.asarray(x)) * valid,
                             atol=1e-5)


def test_factorized_denoiser_refuses_the_joint_agent_head():
  from configs import default
  from jaxplan.nn.predictor import PredictorConfig
  p = default.get_predictor_config()
  p.denoiser = 'factorized'
  with pytest.raises(ValueError, match='agent_head False'):
    PredictorConfig.from_config(p)
  p.agent_head = False
  assert PredictorConfig.from_config(p).denoiser == 'factorized'
  p.denoiser = 'per_agent'
  with pytest.raises(ValueError, match="denoiser must be one of .* got 'per_agent'"):
    PredictorConfig.from_config(p)
  p.denoiser, p.precondition, p.skip_connection = 'joint', True, True
  with pytest.raises(ValueError, match='at most one of precondition and skip_connection'):
    PredictorConfig.from_config(p)


def test_sampling_shapes_keys_and_heads(batch, nets, jitted):
  net, params = nets['graph']
  fn = jitted['graph']
  enc = fn['encode'](params, batch)
  s1 = fn['sample'](params, enc, jax.random.PRNGKey(0))
  s2 = fn['sample'](params, enc, jax.random.PRNGKey(0))
  s3 = fn['sample'](params, enc, jax.random.PRNGKey(1))
  assert s1.shape == (4, 4, 11, 50, 5)
  np.testing.assert_array_equal(s1, s2)
  assert float(jnp.abs(s1 - s3).max()) > 1e-3
  assert float(jnp.abs(s1[:, 0] - s1[:, 1]).max()) > 1e-3      # the M samples differ
  u0 = net.initial_controls(params, s1[:, 0, 0])
  assert u0.shape == (4, 50, 2)
  w = net.cost_weights(params)
  assert all(float(v) > 0 for v in w.values()) and float(w['safety']) == 10.0


def test_ctrv_anchor_makes_a_zero_sample_the_ctrv_future(batch, nets):
  """anchor 'ctrv': x0 = 0 is each agent's CTRV future, and the CTRV future as the log gives
  zero targets (the two sides of the residual parameterisation agree)."""
  net, params = nets['graph']
  zero = lambda den, schedule, shape, key: jnp.zeros(shape)
  anchored = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, anchor='ctrv'),
                                 sampler=zero)
  t = batch.future.shape[2]
  expect = ctrv(batch, t, net.cfg.dt)                                   # [B, A, T, 5]
  enc = anchored.encode(params, batch)
  states = anchored.states(enc, anchored.sample(params, enc, jax.random.PRNGKey(0)))
  valid = np.asarray(batch.agents_valid[:, :, -1])
  assert valid.sum() > 10 and (~valid).sum() > 0
  err = np.abs(np.asarray(states[:, 2] - expect))[valid]                # sample 2 of 4
  err[..., 2] = np.abs(np.asarray(wrap_angle(jnp.asarray(err[..., 2]))))
  # float32 cumulative sums of 50 steps of metre-scale positions: ~1e-5 relative
  assert err.max() < 1e-3, err.max()
  # padded agents: zero actions, so they stay at their (zero) current states
  pad = np.asarray(anchored.sample(params, enc, jax.random.PRNGKey(0)))[:, :, -1]
  np.testing.assert_array_equal(pad, 0.0)
  # the CTRV future as the log: zero targets wherever they count
  x0, mask = anchored.targets(batch.replace(future=expect))
  assert np.asarray(mask).sum() > 100
  assert float(jnp.abs(jnp.where(mask[..., None], x0, 0.0)).max()) < 1e-4
  # and the paper's parameterisation (anchor 'none') with the same zero sample: standing still
  plain = dataclasses.replace(net, sampler=zero)
  np.testing.assert_array_equal(np.asarray(plain.sample(params, plain.encode(params, batch),
                                                        jax.random.PRNGKey(0))), 0.0)


@pytest.mark.parametrize('anchor,power,frame,space', [
    ('ctrv', 1.0, 'ev', 'states'), ('none', 0.0, 'ev', 'states'),
    ('ctrv', 1.0, 'agent', 'states'), ('ctrv', 1.0, 'agent', 'actions')])
def test_state_sample_space_round_trips_the_log(batch, nets, anchor, power, frame, space):
  """sample_space 'states' (and 'actions' with residuals in the agents' frames): a sampler
  that returns the targets reproduces the logged future (x0 -> states -> actions -> integrated
  states), and a zero sample is the anchor's future (CTRV, or standing still at the current
  state for 'none'). Jitted encode reused."""
  net, params = nets['graph']
  cfg = dataclasses.replace(net.cfg, sample_space=space, loss_space='states', anchor=anchor,
                            state_scale_power=power, residual_frame=frame)
  st = dataclasses.replace(net, cfg=cfg)
  enc = jax.jit(st.encode)(params, batch)
  x0, mask = st.targets(batch, enc.anchor)
  # every step logged while the agent is valid now counts, whatever its neighbours (with
  # actions: and the step before it)
  if space == 'states':
    np.testing.assert_array_equal(mask, batch.future_valid & batch.agents_valid[:, :, -1:])
  # the residuals are of order 1 in normalised units
  assert 0.02 < float(jnp.sqrt(jnp.sum(x0 ** 2) / jnp.sum(mask) / 5)) < 3.0
  back = st.to_actions(enc, x0[:, None])                             # [B, 1, A, T, 5]
  states = np.asarray(st.states(enc, back))[:, 0]
  fut = np.asarray(batch.future)
  err = np.abs(states - fut)
  err[..., 2] = np.abs(np.asarray(wrap_angle(jnp.asarray(states[..., 2] - fut[..., 2]))))
  m = np.asarray(mask)
  assert m.sum() > 100
  # float32: metre-scale positions normalised, differenced and summed again over 50 steps
  assert err[m].max() < 1e-3, err[m].max()
  zero = st.to_actions(enc, jnp.zeros((x0.shape[0], 3) + x0.shape[1:]))    # M = 3 samples
  expect = (ctrv(batch, x0.shape[2], cfg.dt) if anchor == 'ctrv'
            else jnp.broadcast_to(batch.agents[:, :, -1:], fut.shape))
  valid = np.asarray(batch.agents_valid[:, :, -1])
  got = np.asarray(st.states(enc, zero))[:, 2]
  np.testing.assert_allclose(got[valid], np.asarray(expect)[valid], atol=1e-3)
  padded = np.broadcast_to(~valid[:, None], zero.shape[:3])          # [B, M, A]
  np.testing.assert_array_equal(np.asarray(zero)[padded], 0.0)        # padded: at rest


def test_state_sample_space_config_errors():
  from configs import default
  p = default.get_predictor_config()
  p.sample_space = 'positions'
  with pytest.raises(ValueError, match="sample_space must be one of .* got 'positions'"):
    PredictorConfig.from_config(p)
  p.sample_space, p.loss_space = 'states', 'actions'
  with pytest.raises(ValueError, match="set predictor.loss_space 'states'"):
    PredictorConfig.from_config(p)
  p.loss_space, p.state_scale = 'states', (1.0, 1.0, 0.0, 1.0, 1.0)
  with pytest.raises(ValueError, match='state_scale needs 5 positive'):
    PredictorConfig.from_config(p)
  p.state_scale, p.state_scale_power = (6.0, 6.0, 0.5, 2.5, 2.5), -1.0
  with pytest.raises(ValueError, match=r'state_scale_power must be in \[0, 3\], got -1.0'):
    PredictorConfig.from_config(p)


def _train(net, params, batch, steps, lr=3e-3, key=0):
  """Adam on the DDPM loss of a fixed batch: `steps` steps in one `lax.scan` (one program, one
  dispatch; a Python loop of jitted steps spent ~40 % of this test's time between steps)."""
  tx = optax.adam(lr)

  def run(params, batch, keys):         # batch an argument: a closed-over array is a constant
    def step(carry, k):
      params, opt = carry
      loss, g = jax.value_and_grad(lambda p: net.loss(p, batch, k)[0])(params)
      upd, opt = tx.update(g, opt, params)
      return (optax.apply_updates(params, upd), opt), loss
    (params, _), losses = jax.lax.scan(step, (params, tx.init(params)), keys)
    return params, losses

  # runtime-bound (300 steps): compiled at full optimisation (tests.helpers.jit_for_runtime)
  params, losses = jit_for_runtime(run)(params, batch,
                                        jax.random.split(jax.random.PRNGKey(key), steps))
  return params, np.asarray(losses)


def test_denoising_loss_falls_tenfold_on_a_fixed_batch(batch, nets):
  # (the factorized denoiser's training is covered by the gradient test above: 300 steps of it
  # cost ~70 s of the suite on a 2-core Xeon)
  net, params = nets['graph']
  _, losses = _train(net, params, batch, 300)
  first, last = losses[:10].mean(), losses[-20:].mean()
  assert last < first / 10, (first, last)


@pytest.mark.slow
def test_samples_cover_several_modes_on_junction_scenes():
  """After a short training run on junction scenes, the best of M = 10 samples ends clearly
  closer to the truth than the average sample (minFDE well below meanFDE); the run is
  tests/nn/multimodality_check.py."""
  from tests.nn import multimodality_check
  out = multimodality_check.main()
  min_fde, mean_fde = out['min_fde'], out['mean_fde']
  assert min_fde < 0.8 * mean_fde, (min_fde, mean_fde)   # measured: 11.7 vs 17.0 m


def test_agent_frame_by_hand():
  """to_agent_frame: an agent heading +90 deg (EV frame) that moves 1 m along +y and has a
  velocity residual of -2 m/s along +y holds +1 m and -2 m/s on its own x axis (along its
  heading), 0 on its y axis; heading residuals untouched; the inverse undoes it."""
  from jaxplan.nn.predictor import to_agent_frame
  x = jnp.array([[[[0.0, 1.0, 0.3, 0.0, -2.0]], [[1.0, 0.0, -0.1, 0.5, 0.0]]]])  # [1, 2, 1, 5]
  heading = jnp.array([[np.pi / 2, np.pi]])                                       # [1, 2]
  got = np.asarray(to_agent_frame(x, heading))
  np.testing.assert_allclose(got[0, 0, 0], [1.0, 0.0, 0.3, -2.0, 0.0], atol=1e-6)
  # heading 180 deg: EV-frame +x is the agent's backwards
  np.testing.assert_allclose(got[0, 1, 0], [-1.0, 0.0, -0.1, -0.5, 0.0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(to_agent_frame(jnp.asarray(got), heading, inverse=True)),
                             np.asarray(x), atol=1e-6)


def test_residual_frame_config_errors():
  from configs import default
  p = default.get_predictor_config()
  p.residual_frame = 'world'
  with pytest.raises(ValueError, match="residual_frame must be one of .* got 'world'"):
    PredictorConfig.from_config(p)
  p.residual_frame, p.action_scale = 'agent', (1.0, 2.0, 0.05, 0.3, 0.3)
  with pytest.raises(ValueError, match='equal x / y'):
    PredictorConfig.from_config(p)


def test_noise_draws_average_the_loss_of_their_keys(batch, nets, jitted):
  """predictor.noise_draws n: the loss is the mean of n single-draw losses, one per key of
  jax.random.split(key, n), against the same encoding (each draw its own step and noise)."""
  net, params = nets['graph']
  enc = jitted['graph']['encode'](params, batch)
  key = jax.random.key(3)
  multi = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, noise_draws=3))
  got = float(jax.jit(multi.predictor_loss)(params, enc, batch, key)[0])
  one = jax.jit(net.predictor_loss)
  each = [float(one(params, enc, batch, k)[0]) for k in jax.random.split(key, 3)]
  # float32 sums over ~10^4 entries, batched by vmap in one and not in the other
  np.testing.assert_allclose(got, np.mean(each), rtol=1e-4)
  assert np.std(each) > 1e-3 * np.mean(each)     # the draws differ: the mean is not one of them
  from configs import default
  p = default.get_predictor_config()
  p.noise_draws = 0
  with pytest.raises(ValueError, match='noise_draws must be an integer >= 1, got 0'):
    PredictorConfig.from_config(p)


def test_sampler_step_share_trains_at_the_ddim_steps(batch, nets, jitted, monkeypatch):
  """predictor.sampler_step_share 1: the DDPM loss queries the denoiser only at the steps the
  DDIM sampler of predictor.ddim_steps visits (0: at others too)."""
  net, params = nets['graph']
  enc = jitted['graph']['encode'](params, batch)
  seen = []
  denoise = type(net).denoise

  def recording(self, params, enc, x_k, k):
    jax.debug.callback(lambda k: seen.append(np.asarray(k)), k)
    return denoise(self, params, enc, x_k, k)
  monkeypatch.setattr(type(net), 'denoise', recording)
  steps = set(diffusion.ddim_timesteps(net.cfg.diffusion_steps, net.cfg.ddim_steps).tolist())
  for share in (1.0, 0.0):
    focused = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, sampler_step_share=share))
    loss = jax.jit(focused.predictor_loss)
    for i in range(8):
      jax.block_until_ready(loss(params, enc, batch, jax.random.key(i))[0])
    drawn = set(np.concatenate(seen).tolist())
    assert (drawn <= steps) == (share == 1.0), (share, drawn, steps)
    seen.clear()


@pytest.fixture(scope='module')
def mean_head_net(batch):
  cfg = dataclasses.replace(CFG, anchor='ctrv', loss_space='states', mean_head=True,
                            mean_head_weight=0.5)
  return init(jax.random.PRNGKey(1), batch, cfg)


def test_mean_head_is_added_to_every_sample_and_is_its_own_regression(batch, mean_head_net):
  """predictor.mean_head: a zero diffusion sample is the head's mean (not the anchor); the loss
  is the DDPM loss of x0's residual to the mean plus weight x the mean's own squared error;
  the DDPM term sends no gradient into the head, its regression does."""
  net, params = mean_head_net
  enc = jax.jit(net.encode)(params, batch)
  valid = np.asarray(batch.agents_valid[:, :, -1])
  mean = np.asarray(enc.x0_mean)
  assert np.abs(mean[valid]).max() > 1e-3 and np.abs(mean[~valid]).max() == 0.0
  zero = dataclasses.replace(net, sampler=lambda den, schedule, shape, key: jnp.zeros(shape))
  got = np.asarray(jax.jit(lambda p, e: zero.sample(p, e, jax.random.PRNGKey(0),
                                                    num_samples=2))(params, enc))
  want = np.asarray(net.to_actions(enc, enc.x0_mean[:, None]))
  np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), atol=1e-6)
  plain = np.asarray(net.to_actions(enc, jnp.zeros_like(enc.x0_mean)[:, None]))   # = CTRV
  assert np.abs(got[:, 0] - plain[:, 0])[valid].max() > 1e-3

  key = jax.random.key(5)
  loss, metrics = jax.jit(net.predictor_loss)(params, enc, batch, key)
  x0, mask = net.targets(batch, enc.anchor)
  m = mask[..., None]
  den = lambda x, k: net.denoise(params, enc, x, k)
  from jaxplan import diffusion
  ddpm, _ = jax.jit(lambda: diffusion.ddpm_loss(den, net.schedule, (x0 - enc.x0_mean) * m, m,
                                                key, cumulative_axis=2))()
  fit = diffusion.masked_square_error(enc.x0_mean - x0, m, 2)
  # float32 sums over ~10^4 entries, in two differently fused programs: ~1e-6 relative
  np.testing.assert_allclose(float(metrics['denoise_loss']), float(ddpm), rtol=1e-4)
  np.testing.assert_allclose(float(metrics['mean_head_loss']), float(fit), rtol=1e-4)
  np.testing.assert_allclose(float(loss), float(ddpm) + 0.5 * float(fit), rtol=1e-4)

  def terms(p):                       # both terms' gradients in one program
    out = lambda q: net.predictor_loss(q, net.encode(q, batch), batch, key)[1]
    return (jax.grad(lambda q: out(q)['denoise_loss'])(p),
            jax.grad(lambda q: out(q)['mean_head_loss'])(p))
  g_ddpm, g_fit = jax.jit(terms)(params)
  head = lambda g: np.concatenate([np.ravel(x) for x in jax.tree.leaves(g['mean_head'])])
  assert np.abs(head(g_ddpm)).max() == 0.0
  assert np.abs(head(g_fit)).max() > 1e-4


@pytest.mark.parametrize('enc', ['graph_relative', 'relative_occupancy'])
def test_encoders_are_equivariant_to_the_order_of_the_agents(batch, nets, enc):
  """Permuting the surrounding agents' slots permutes their encodings O [B, A, H, D] and
  changes nothing else: no attention, mask or pair feature mixes up which agent is which (the
  EV keeps slot 0, the padded slot stays last). The denoiser's memory is slot-aware on purpose
  (a learned embedding per slot), so it is the encoder that is checked."""
  net, params = nets[enc]
  a = batch.agents.shape[1]
  perm = np.r_[0, np.random.default_rng(0).permutation(np.arange(1, a - 1)), a - 1]
  per_agent = ('agents', 'agents_valid', 'agents_type', 'agents_size', 'future', 'future_valid',
               'local_lanes', 'local_lanes_valid')
  permuted = batch.replace(**{f: getattr(batch, f)[:, perm] for f in per_agent})
  encode = jax.jit(lambda p, b: net._net(p).encoder(b))
  (o1, m1), (o2, m2) = encode(params, batch), encode(params, permuted)
  np.testing.assert_array_equal(np.asarray(m2), np.asarray(m1)[:, perm])
  # a permutation only reorders float32 sums (softmax over the keys, the contractions): a few
  # eps per layer at |O| ~ 1 after the LayerNorms; 2e-5 is about 100 eps at |O| = 2
  np.testing.assert_allclose(np.asarray(o2), np.asarray(o1)[:, perm], atol=2e-5)
  assert np.abs(np.asarray(o1)[:, 1:-1] - np.asarray(o1)[:, perm[1:-1]]).max() > 1e-2


def test_without_scene_leaves_the_denoiser_blind_to_the_scene(batch, nets, jitted):
  """Classifier-free guidance's unconditional denoiser: with the scene dropped its output does
  not change when the scene's memory and per-agent encoding are replaced by anything; with it
  kept, it does."""
  from jaxplan.nn.predictor import without_scene
  net, params = nets['graph']
  enc = jitted['graph']['encode'](params, batch)
  b = enc.agent_mask.shape[0]
  x = jax.random.normal(jax.random.key(4), (b,) + enc.anchor.shape[1:])
  k = jnp.full((b,), 40, jnp.int32)
  other = enc._replace(memory=jax.tree.map(lambda m: m + 3.0, enc.memory),
                       agent_feat=enc.agent_feat + 3.0)
  den = jitted['graph']['denoise']
  drop = jnp.array([True, False] + [False] * (b - 2))
  a = np.asarray(den(params, without_scene(enc, drop), x, k))
  c = np.asarray(den(params, without_scene(other, drop), x, k))
  np.testing.assert_allclose(a[0], c[0], atol=1e-5)          # dropped: the scene is not read
  assert np.max(np.abs(a[1] - c[1])) > 1e-2                  # kept: it is


def test_guided_samples_extrapolate_from_the_unconditional_ones(batch, nets):
  """guidance w: with one DDIM step (x0 = the guided denoiser's output at pure noise, the same
  noise for the same key) the sample is (1 + w) x the conditional sample - w x the sample of
  the scene-less encoding, in physical actions too (to_actions is affine in x0)."""
  from jaxplan.nn.predictor import without_scene
  net, params = nets['graph']
  enc = jax.jit(net.encode)(params, batch)
  w = 1.5
  guided = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, cond_dropout=0.1,
                                                            guidance=w, clip=None))
  plain = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, clip=None))
  key = jax.random.key(5)
  sample = lambda n, e: np.asarray(jax.jit(lambda p, e: n.sample(p, e, key, num_steps=1))(
      params, e))
  bare = without_scene(enc, jnp.ones(enc.agent_mask.shape[:1], bool))
  s_c, s_u, s_w = sample(plain, enc), sample(plain, bare), sample(guided, enc)
  assert np.max(np.abs(s_c - s_u)) > 1e-3                    # the scene matters
  # float32, one network pass each; values of order 1
  np.testing.assert_allclose(s_w, (1 + w) * s_c - w * s_u, atol=1e-4)


def test_cond_dropout_trains_the_dropped_scenes_without_their_scene(batch, nets, jitted):
  """predictor.cond_dropout p: the scenes drawn (Bernoulli(p) from the loss key's second half)
  score the DDPM loss of the scene-less encoding; a config guiding an unconditional-less model
  is refused."""
  from jaxplan.nn.predictor import without_scene
  net, params = nets['graph']
  enc = jitted['graph']['encode'](params, batch)
  b = enc.agent_mask.shape[0]
  drop_net = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, cond_dropout=0.5))
  for seed in range(20):                     # a key that drops some scenes and keeps others
    key, drop_key = jax.random.split(jax.random.key(seed))
    drop = jax.random.bernoulli(drop_key, 0.5, (b,))
    if 0 < int(drop.sum()) < b:
      break
  got = float(jax.jit(drop_net.predictor_loss)(params, enc, batch, jax.random.key(seed))[0])
  want = float(jax.jit(net.predictor_loss)(params, without_scene(enc, drop), batch, key)[0])
  kept = float(jax.jit(net.predictor_loss)(params, enc, batch, key)[0])
  np.testing.assert_allclose(got, want, rtol=1e-5)
  assert abs(got - kept) > 1e-3 * kept
  from configs import default
  p = default.get_predictor_config()
  p.guidance = 1.0
  with pytest.raises(ValueError, match='guidance > 0 needs the unconditional denoiser'):
    PredictorConfig.from_config(p)
  p.cond_dropout = 1.0
  with pytest.raises(ValueError, match=r'cond_dropout must be in \[0, 1\)'):
    PredictorConfig.from_config(p)


def test_oversampled_samples_are_the_kmeans_means_of_the_plain_draws(batch, nets):
  """predictor.oversample k: the M samples are `clustering.reduce_samples` of the k M plain
  draws of the same key (k-means over every existing agent's positions, from the first M), so
  each is the mean of the draws nearest it; training's samples (single-step, or multi-step with
  oversample=1) are never reduced; padded agents do not enter the distance."""
  from jaxplan import clustering
  net, params = nets['graph']
  enc = jax.jit(net.encode)(params, batch)
  key, m, k = jax.random.key(3), 2, 3
  over = dataclasses.replace(net, cfg=dataclasses.replace(net.cfg, oversample=k, reduce_iters=4))
  got = jax.jit(lambda p, e: over.sample(p, e, key, num_samples=m))(params, enc)
  plain = np.asarray(jax.jit(lambda p, e: net.sample(p, e, key, num_samples=m * k))(params, enc))
  assert got.shape == (4, m, 11, 50, 5)
  # by hand: Lloyd in numpy on the existing agents' positions
  pos = np.cumsum(plain[..., :2], axis=-2)
  mask = np.asarray(enc.agent_mask)
  for b in range(4):
    f = pos[b][:, mask[b]].reshape(m * k, -1)
    c = f[:m].copy()
    for _ in range(4):
      a = ((f[:, None] - c[None]) ** 2).sum(-1).argmin(1)
      c = np.stack([f[a == j].mean(0) if (a == j).any() else c[j] for j in range(m)])
    a = ((f[:, None] - c[None]) ** 2).sum(-1).argmin(1)
    want = np.stack([plain[b][a == j].mean(0) if (a == j).any() else plain[b][j]
                     for j in range(m)])
    np.testing.assert_allclose(np.asarray(got[b]), want, rtol=1e-4, atol=1e-4)
  assert np.abs(np.asarray(got) - plain[:, :m]).max() > 1e-3        # not the first M draws
  one = jax.jit(lambda p, e: over.sample(p, e, key, num_samples=m, single_step=True))(params, enc)
  ref = jax.jit(lambda p, e: net.sample(p, e, key, num_samples=m, single_step=True))(params, enc)
  np.testing.assert_array_equal(np.asarray(one), np.asarray(ref))
  # training's multi-step samples (train.joint_sample_steps) pass oversample=1: plain draws
  one = jax.jit(lambda p, e: over.sample(p, e, key, num_samples=m, oversample=1))(params, enc)
  ref = jax.jit(lambda p, e: net.sample(p, e, key, num_samples=m))(params, enc)
  np.testing.assert_array_equal(np.asarray(one), np.asarray(ref))
  assert clustering.REDUCTIONS == ('mean', 'medoid')
  with pytest.raises(ValueError, match='oversample must be an integer >= 1'):
    PredictorConfig.from_config({'oversample': 0})
  with pytest.raises(ValueError, match="reduce must be one of"):
    PredictorConfig.from_config({'reduce': 'median'})
