"""Swap the scene encoder and train a few steps.

    python examples/swap_encoder.py [--steps 40]

An encoder is an nnx.Module: encoder(batch) -> (O [B, A, H, D], agent_mask [B, A]).
`register_encoder(name, cls)` makes it a config value (`predictor.encoder = name`), and the
same training step trains it. Here: the directed-lane-graph encoder without its graph
attention (each lane segment encoded alone, no successor / neighbour messages), against the
default, pre-trained for the same steps on the same batches; it prints the parameter counts
and the DDPM loss over the last steps.
"""
import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from examples.common import pretrain, small_config  # noqa: E402
from jaxplan.nn.encoders import ENCODERS, MLP, SceneEncoder, register_encoder  # noqa: E402


class NoGraphEncoder(SceneEncoder):
  """SceneEncoder whose lane nodes never exchange messages: the graph attention is left out."""

  def __init__(self, dim, heads, gat_layers=0, *, rngs: nnx.Rngs, input_scale=(1.0, 1.0)):
    del gat_layers
    self._init_common(dim, heads, rngs, input_scale)
    self.lane_mlp = MLP([5, dim, dim], rngs=rngs)
    self.a2l = nnx.MultiHeadAttention(heads, dim, dim, dim, rngs=rngs, decode=False,
                                      keep_rngs=False)

  def lanes(self, batch):
    """Lane-node features [B, L, D]: max-pooled point features of each segment alone."""
    pts = self.lane_mlp(self._map(batch.lanes))                         # [B, L, P, D]
    return jnp.where(batch.lanes_valid[..., None], jnp.max(pts, axis=2), 0.0)


if 'no_graph' not in ENCODERS:      # a REPL may run this file twice
  register_encoder('no_graph', NoGraphEncoder)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--steps', type=int, default=40)
  ap.add_argument('--cache_dir', default=os.path.join(tempfile.gettempdir(), 'jaxplan-examples'))
  args = ap.parse_args(argv)
  out = {}
  for name in ('graph', 'no_graph'):
    _, params, _, losses = pretrain(small_config(args.cache_dir, encoder=name), args.steps)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params['encoder']))
    tail = float(np.mean(losses[-max(1, args.steps // 4):]))
    out[name] = dict(encoder_params=n, first_loss=losses[0], last_loss=tail)
  print(f'\n{"encoder":10s} {"encoder params":>15s} {"loss, step 1":>13s} '
        f'{"loss, last 25 %":>16s}')
  for name, r in out.items():
    print(f'{name:10s} {r["encoder_params"]:15d} {r["first_loss"]:13.3f} {r["last_loss"]:16.3f}')
  return out


if __name__ == '__main__':
  main()
