"""configs/synthetic.py trained on a pool that mixes the risk families in (issue #16, the learned
side of the CVaR question): half of the training scenes are risk scenes (`jaxplan.data.risk`:
crossing, lead_brake, pedestrian, cut_in; the dangerous mode with p in {0.1, 0.3, 0.5}), so the
predictor sees the minority futures that planning against M samples with CVaR is for. The
default traffic never brakes hard and its pedestrians wait for gaps, so a predictor trained on
it alone puts almost no mass on them (bench/results/cvar.md). 1000 training scenes, so the
default traffic keeps the 500 configs/synthetic.py trained on until 2026-12-23 (it has 2000
since; the runs of bench/results/cvar.md were made on these 1000). Validation stays default
traffic.

  python train.py --config configs/risk.py --workdir runs/risk
  python bench/cvar.py --trained runs/risk --config configs/risk.py
"""
from configs import synthetic


def get_config(size: str = 'full'):
  c = synthetic.get_config(size)
  c.input.risk_share = 0.5
  if size == 'full':
    c.input.train_scenes = 1000
  return c
