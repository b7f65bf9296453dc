"""The paper's settings on Argoverse 2 (11 s scenarios, the same 7 s windows as WOMD):

  python -m jaxplan.data.convert --source av2 --input 'AV2/train/*' --out data/av2/train
  python -m jaxplan.data.convert --source av2 --input 'AV2/val/*' --out data/av2/val
  python train.py --config configs/av2.py --workdir runs/av2

The same settings as configs/womd.py, with its `PAPER` values and its `DEVIATIONS` (checked by
tests/train/test_paper_configs.py).
"""
from configs import default, womd


def get_config():
  c = default.get_config()
  womd.paper_predictor(c)
  womd.paper_training(c)
  c.input.source = 'shards'
  c.input.train_dir = 'data/av2/train'
  c.input.val_dir = 'data/av2/val'
  return c
