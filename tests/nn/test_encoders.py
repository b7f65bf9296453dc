"""predictor.input_scale: what the encoders divide their inputs by, by hand and as a whole."""
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxplan.batch import collate
from jaxplan.data.features import FeatureConfig, make_samples
from jaxplan.data.synthetic import generate_scene
from jaxplan.nn.encoders import ENCODERS, map_inputs, motion_inputs
from jaxplan.nn.predictor import PredictorConfig

POS, SPEED = 20.0, 10.0


@pytest.fixture(scope='module')
def batch():
  return collate(make_samples(generate_scene(0), FeatureConfig())[:2])


def test_inputs_by_hand(batch):
  m = np.asarray(motion_inputs(batch, POS, SPEED))
  raw = np.asarray(motion_inputs(batch))
  np.testing.assert_allclose(m[..., :2], raw[..., :2] / POS, rtol=1e-6)       # x, y
  np.testing.assert_allclose(m[..., 2:4], raw[..., 2:4])                      # cos, sin h
  np.testing.assert_allclose(m[..., 4:6], raw[..., 4:6] / SPEED, rtol=1e-6)   # vx, vy
  np.testing.assert_allclose(m[..., 6:], raw[..., 6:])                        # size, valid
  lane = jnp.array([[30.0, -4.0, 0.5, 13.0, 2.0]])        # x, y, heading, speed limit, type
  np.testing.assert_allclose(map_inputs(lane, POS, SPEED), [[1.5, -0.2, 0.5, 1.3, 2.0]],
                             rtol=1e-6)
  np.testing.assert_allclose(map_inputs(jnp.array([[30.0, -4.0]]), POS, SPEED), [[1.5, -0.2]],
                             rtol=1e-6)                   # crosswalk points: x, y only


def _divided(b):
  """The batch with every input the encoders scale divided by hand."""
  def lanes(x):
    return x.at[..., :2].divide(POS).at[..., 3].divide(SPEED)
  return b.replace(agents=b.agents.at[..., :2].divide(POS).at[..., 3:5].divide(SPEED),
                   lanes=lanes(b.lanes), local_lanes=lanes(b.local_lanes),
                   crosswalks=b.crosswalks / POS)


@pytest.mark.parametrize('name', ['graph', 'vector'])
def test_input_scale_is_the_encoder_on_divided_inputs(batch, name):
  """An encoder with input_scale (20 m, 10 m/s) gives what the same weights give at (1, 1) on
  inputs divided by hand, and not what they give on the raw inputs."""
  scaled = ENCODERS[name](16, 2, 1, rngs=nnx.Rngs(0), input_scale=(POS, SPEED))
  raw = ENCODERS[name](16, 2, 1, rngs=nnx.Rngs(0))
  got, mask = scaled(batch)
  want, _ = raw(_divided(batch))
  m = np.asarray(mask)
  assert m.sum() >= 4
  np.testing.assert_allclose(np.asarray(got)[m], np.asarray(want)[m], rtol=1e-4, atol=1e-5)
  assert np.abs(np.asarray(raw(batch)[0])[m] - np.asarray(got)[m]).max() > 1e-2


def test_input_scale_config_errors():
  from configs import default
  p = default.get_predictor_config()
  p.input_scale = (20.0, 0.0)
  with pytest.raises(ValueError, match=r'input_scale needs 2 positive numbers \(m, m/s\)'):
    PredictorConfig.from_config(p)


def test_an_encoder_without_input_scale_still_builds_at_the_default(batch):
  """An encoder registered with the protocol from before predictor.input_scale (no such
  keyword) builds at input_scale (1, 1): the keyword is passed only where it scales."""
  import dataclasses
  import jax
  from jaxplan.nn.encoders import SceneEncoder, register_encoder
  from jaxplan.nn.predictor import init

  class Legacy(SceneEncoder):
    def __init__(self, dim, heads, gat_layers, *, rngs):
      super().__init__(dim, heads, gat_layers, rngs=rngs)

  register_encoder('legacy_for_test', Legacy)
  try:
    cfg = PredictorConfig(encoder='legacy_for_test', dim=16, heads=2, gat_layers=1,
                          denoiser_layers=1)
    net, params = init(jax.random.PRNGKey(0), batch, cfg)
    enc = net.encode(params, batch)
    assert np.isfinite(np.asarray(enc.agent_feat)).all()
    with pytest.raises(TypeError, match='input_scale'):
      init(jax.random.PRNGKey(0), batch, dataclasses.replace(cfg, input_scale=(20.0, 10.0)))
  finally:
    del ENCODERS['legacy_for_test']
