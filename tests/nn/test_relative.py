"""The relative-pose encoder's inputs (jaxplan/nn/relative.py), by hand and under a rigid motion
of the whole scene."""
import jax.numpy as jnp
import numpy as np

from jaxplan.nn.relative import POSITION_SCALE, SPEED_SCALE, agent_pair_features, \
    lane_pair_features


def _scene():
  # agent 0 at (10, 0) heading +90 deg; agent 1 5 m ahead of it, same heading, 2 m/s; agent 2
  # 3 m to agent 0's right (EV-frame +x), heading 0, 1 m/s along EV x
  current = jnp.array([[[10.0, 0.0, np.pi / 2, 0.0, 0.0],
                        [10.0, 5.0, np.pi / 2, 0.0, 2.0],
                        [13.0, 0.0, 0.0, 1.0, 0.0]]])
  # one lane node of 5 points running from (10, 2) to (10, 10) along +y
  ys = jnp.linspace(2.0, 10.0, 5)
  lanes = jnp.stack([jnp.full(5, 10.0), ys, jnp.full(5, np.pi / 2), jnp.zeros(5), jnp.ones(5)],
                    -1)[None, None]
  return current, lanes


def test_agent_pairs_by_hand():
  current, _ = _scene()
  f = np.asarray(agent_pair_features(current))[0]                     # [A, A, 7]
  # agent 1 seen from agent 0: 5 m ahead, same heading, 2 m/s forward
  np.testing.assert_allclose(f[0, 1], [5 / POSITION_SCALE, 0, 1, 0, 2 / SPEED_SCALE, 0,
                                       5 / POSITION_SCALE], atol=1e-6)
  # agent 2 from agent 0: 3 m to its right, heading -90 deg relative, moving to its right
  np.testing.assert_allclose(f[0, 2], [0, -3 / POSITION_SCALE, 0, -1, 0, -1 / SPEED_SCALE,
                                       3 / POSITION_SCALE], atol=1e-6)
  # agent 0 from agent 2 (heading 0): 3 m behind, heading +90 deg relative, at rest
  np.testing.assert_allclose(f[2, 0], [-3 / POSITION_SCALE, 0, 0, 1, 0, 0, 3 / POSITION_SCALE],
                             atol=1e-6)
  np.testing.assert_allclose(f[1, 1, :2], 0.0, atol=1e-6)             # itself: at the origin


def test_lane_pairs_by_hand():
  current, lanes = _scene()
  f = np.asarray(lane_pair_features(current, lanes))[0]               # [A, L, 8]
  # from agent 0: the node starts 2 m ahead, its middle point 6 m, its end 10 m; aligned
  np.testing.assert_allclose(f[0, 0], [2 / POSITION_SCALE, 0, 6 / POSITION_SCALE, 0,
                                       10 / POSITION_SCALE, 0, 1, 0], atol=1e-6)
  # from agent 2 (heading 0, at (13, 0)): the node lies 3 m behind it, 2-10 m to its left, pointing left
  np.testing.assert_allclose(f[2, 0], [-3 / POSITION_SCALE, 2 / POSITION_SCALE,
                                       -3 / POSITION_SCALE, 6 / POSITION_SCALE,
                                       -3 / POSITION_SCALE, 10 / POSITION_SCALE, 0, 1], atol=1e-6)


def test_features_do_not_change_under_a_rigid_motion_of_the_scene():
  """Rotating and translating every pose of the scene (another EV frame) changes no relative
  feature: the keys depend on the agents' and lanes' poses relative to each other only."""
  rng = np.random.default_rng(0)
  current = jnp.asarray(np.c_[rng.normal(0, 20, (1, 6, 2)).reshape(6, 2),
                              rng.uniform(-3, 3, 6), rng.normal(0, 5, (6, 2))][None], jnp.float32)
  lanes = jnp.asarray(np.concatenate([rng.normal(0, 30, (1, 4, 7, 2)),
                                      rng.uniform(-3, 3, (1, 4, 7, 1)),
                                      np.ones((1, 4, 7, 2))], -1), jnp.float32)
  th, t = 0.7, jnp.array([4.0, -9.0])
  rot = jnp.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
  move = lambda xy: xy @ rot.T + t
  c2 = current.at[..., :2].set(move(current[..., :2])).at[..., 2].add(th)
  c2 = c2.at[..., 3:5].set(current[..., 3:5] @ rot.T)
  l2 = lanes.at[..., :2].set(move(lanes[..., :2])).at[..., 2].add(th)
  np.testing.assert_allclose(agent_pair_features(c2), agent_pair_features(current), atol=1e-4)
  np.testing.assert_allclose(lane_pair_features(c2, l2), lane_pair_features(current, lanes),
                             atol=1e-4)


def _reference_attention(att, mlp, x, kv, feats, mask):
  """RelativeAttention as its docstring defines it, in float64 numpy: keys and values
  W_k (kv_j + r_ij), W_v (kv_j + r_ij) with r_ij = mlp(feats_ij), softmax over valid j."""
  p = lambda lin: (np.asarray(lin.kernel[...], np.float64), np.asarray(lin.bias[...], np.float64))
  lin = lambda v, wb: v @ wb[0] + wb[1]
  hid = feats
  for layer in mlp.layers[:-1]:
    hid = np.maximum(lin(hid, p(layer)), 0.0)
  rel = lin(hid, p(mlp.layers[-1]))                                       # [B, Q, K, D]
  kin = kv[:, None] + rel
  b, q_len, d = x.shape
  h = att.heads
  q = lin(x, p(att.q)).reshape(b, q_len, h, d // h)
  k = lin(kin, p(att.k)).reshape(b, q_len, -1, h, d // h)
  v = lin(kin, p(att.v)).reshape(b, q_len, -1, h, d // h)
  out = np.zeros((b, q_len, h, d // h))
  for bi in range(b):
    for qi in range(q_len):
      keys = np.flatnonzero(mask[bi, qi])
      for hi in range(h if keys.size else 0):
        s = k[bi, qi, keys, hi] @ q[bi, qi, hi] / np.sqrt(d / h)
        w = np.exp(s - s.max()) / np.exp(s - s.max()).sum()
        out[bi, qi, hi] = w @ v[bi, qi, keys, hi]
  out = lin(out.reshape(b, q_len, d), p(att.o))
  return np.where(mask.any(-1)[..., None], out, 0.0)


def test_relative_attention_matches_the_unmerged_reference():
  """The merged key / value projection of the pose MLP's output layer is the same function as
  adding r_ij to kv_j before W_k and W_v; a query with no valid key gets zero."""
  from flax import nnx

  from jaxplan.nn.encoders import MLP
  from jaxplan.nn.relative import RelativeAttention
  rngs = nnx.Rngs(0)
  d, e = 8, 7
  att, mlp = RelativeAttention(d, 2, rngs=rngs), MLP([e, d, d], rngs=rngs)
  rng = np.random.default_rng(5)
  for lin in (*mlp.layers, att.q, att.k, att.v, att.o):      # biases start at 0: make them count
    lin.bias[...] = jnp.asarray(rng.normal(size=lin.bias[...].shape), jnp.float32)
  x, kv = rng.normal(size=(2, 3, d)), rng.normal(size=(2, 4, d))
  feats = rng.normal(size=(2, 3, 4, e))
  mask = rng.random((2, 3, 4)) < 0.6
  mask[0, 1] = False                                                      # no valid key
  mask[1, 2] = True
  out = att(jnp.asarray(x, jnp.float32), jnp.asarray(kv, jnp.float32),
            mlp.hidden(jnp.asarray(feats, jnp.float32)), mlp.layers[-1], jnp.asarray(mask))
  ref = _reference_attention(att, mlp, x, kv, feats, mask)
  # float32 against float64, O(1) weights and inputs, sums over <= 8 terms
  np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-4, atol=1e-5)
  assert np.all(np.asarray(out)[0, 1] == 0)
