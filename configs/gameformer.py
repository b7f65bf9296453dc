"""The GameFormer baseline (jaxplan/nn/gameformer.py) on the results run's data and budget:
configs/synthetic.py with the diffusion predictor swapped for GameFormer's level-k decoder (same
encoder, widths, planner, training stages and steps), evaluated as its own rows.

  python train.py --config configs/gameformer.py --workdir runs/gameformer
  python train.py --config configs/gameformer.py:smoke --workdir /tmp/g   # tiny, for the tests

Rows (jaxplan/eval/baselines.py): `gameformer` (the planner against the most likely joint mode,
the seed paper's row), `gameformer_modes` (all modes as samples under CVaR: ours with a GameFormer
predictor) and `il` (the EV's trajectory in the most likely mode, no planner: GameFormer's own
open-loop plan). The joint stage trains the control MLP, the cost weights and the predictor
through the planner against the most likely mode, with GameFormer's own loss in place of the
DDPM term.
"""
from configs import synthetic


def get_config(size: str = 'full'):
  c = synthetic.get_config(size)
  c.predictor.kind = 'gameformer'
  modes = c.predictor.gameformer.modes
  c.eval.num_samples = modes if size == 'full' else min(modes, c.eval.num_samples)
  c.eval.ablations = ('gameformer', 'gameformer_modes', 'il', 'oracle')
  c.eval.closed_loop.ablations = ('gameformer', 'gameformer_modes')
  c.eval.closed_loop.reactive = ('gameformer',)
  if size == 'smoke':
    c.predictor.gameformer.levels = 1
    c.predictor.gameformer.modes = 2
  return c
