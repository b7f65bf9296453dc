"""Why the M samples do not help (issue #7's investigation): joint-stage recipes, CVaR delta and
the collision weight, on the default config (minutes on 2 cores).

One pre-training run (configs/default.py's 600 steps, stopped there) is shared: every recipe
copies its step-600 checkpoint and trains the 300 joint steps with its own overrides, then ours
and dipp are evaluated open loop on 40 held-out scenes; the last recipe is also evaluated with
other CVaR levels and collision weights, and the first against the logged future (oracle).

  python bench/joint_recipes.py            # writes bench/results/joint_recipes.md
"""
import argparse
import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from bench.common import header  # noqa: E402
from bench.synthetic import read_csv, paired  # noqa: E402
from configs import default  # noqa: E402
from jaxplan.eval.run import evaluate  # noqa: E402
from jaxplan.train.loop import train_and_evaluate  # noqa: E402

RECIPES = (  # name, what, overrides of config.train
    ('default', 'the CPU default: L_pred on the single-step sample (EV + agents), planner '
     'gradient into the EV actions', {}),
    ('no_pred', 'no L_pred (DDPM term only), planner gradient into the EV actions',
     {'loss_weights.prediction': 0.0}),
    ('no_planner_grad', 'L_pred on, no planner gradient into the predictor',
     {'planner_grad_to_ev': False}),
    ('diverse', 'no L_pred, no planner gradient into the predictor (the predictor keeps the '
     'DDPM loss alone)', {'loss_weights.prediction': 0.0, 'planner_grad_to_ev': False}),
)
SWEEPS = (  # evaluated on the last recipe: name, overrides of the config
    ('delta 0.3', {'planner.cvar_delta': 0.3}),
    ('delta 1.0 (mean over samples)', {'planner.cvar_delta': 1.0}),
    ('collision weight 50', {'planner.fixed_weights.safety': 50.0}),
)


def _config(val_scenes, train=None, other=None):
  c = default.get_config()
  c.input.val_scenes = val_scenes
  c.update_from_flattened_dict({f'train.{k}': v for k, v in (train or {}).items()})
  c.update_from_flattened_dict(dict(other or {}))
  return c


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--workdir', default='runs/joint_recipes')
  ap.add_argument('--out', default='bench/results/joint_recipes.md')
  ap.add_argument('--val_scenes', type=int, default=40)
  args = ap.parse_args()
  base = os.path.join(args.workdir, 'pretrain')
  c0 = _config(args.val_scenes)
  pre = c0.train.pretrain_steps
  if not os.path.isdir(os.path.join(base, 'checkpoints', str(pre))):   # shared pre-training,
    train_and_evaluate(c0, base, progress=False, stop_after=pre)       # same LR schedule

  lines = []
  for name, what, over in RECIPES:
    wd = os.path.join(args.workdir, name)
    ck = os.path.join(wd, 'checkpoints', str(pre))
    if not os.path.isdir(os.path.join(wd, 'checkpoints')):
      shutil.copytree(os.path.join(base, 'checkpoints', str(pre)), ck)
    c = _config(args.val_scenes, over)
    final, _ = train_and_evaluate(c, wd, progress=False)
    abl = ('ours', 'dipp', 'oracle') if name == 'default' else ('ours', 'dipp')
    res = evaluate(c, wd, abl, closed_loop=False, progress=False)
    lines.append((name, what, final, res, wd, None))
  last = RECIPES[-1]
  for sweep, other in SWEEPS:
    c = _config(args.val_scenes, last[2], other)
    wd = os.path.join(args.workdir, last[0])
    out = os.path.join(wd, 'eval_' + sweep.split(' (')[0].replace(' ', '_'))
    res = evaluate(c, wd, ('ours', 'dipp'), closed_loop=False, progress=False, out=out)
    lines.append((f'{last[0]}, {sweep}', '', None, res, wd, out))

  text = header('Joint-stage recipes, CVaR level and collision weight (issue #7)')
  text += (f'configs/default.py ({pre} pre-training steps shared, then '
           f'{c0.train.num_steps - pre} joint steps per recipe), open loop on the '
           f'{args.val_scenes}-scene validation split; ours and dipp share the model, the M = '
           f'{c0.eval.num_samples} samples and the initial controls. Paired differences are '
           'per sample with a 95% normal interval.\n\n')
  text += '| recipe | what | ' + ' | '.join(
      ('diversity m', 'minADE m', 'ours collision %', 'dipp collision %', 'ours − dipp pp',
       'ours drove into %', 'dipp drove into %', 'ours off-route %', 'ours L2@5s m',
       'dipp L2@5s m')) + ' |\n' + '|---' * 12 + '|\n'
  for name, what, _, res, wd, out in lines:
    d = out or os.path.join(wd, 'eval')
    a = read_csv(os.path.join(d, 'open_loop_ours.csv'))
    b = read_csv(os.path.join(d, 'open_loop_dipp.csv'))
    m, h, _ = paired(a['collision'], b['collision'])
    oo, od = res['open_loop']['ours'], res['open_loop']['dipp']
    cells = [f"{oo['diversity'][0]:.2f}", f"{oo['min_ade'][0]:.2f}",
             f"{oo['collision'][0] * 100:.1f}", f"{od['collision'][0] * 100:.1f}",
             f'{m * 100:.1f} ± {h * 100:.1f}', f"{oo['collision_ahead'][0] * 100:.1f}",
             f"{od['collision_ahead'][0] * 100:.1f}", f"{oo['off_route'][0] * 100:.1f}",
             f"{oo['plan_l2_5s'][0]:.2f}", f"{od['plan_l2_5s'][0]:.2f}"]
    text += f'| {name} | {what} | ' + ' | '.join(cells) + ' |\n'
  orc = lines[0][3]['open_loop']['oracle']
  text += (f"\nThe planner against the logged future (oracle, recipe default): collision "
           f"{orc['collision'][0] * 100:.1f}%, drove into {orc['collision_ahead'][0] * 100:.1f}%, "
           f"L2@5s {orc['plan_l2_5s'][0]:.2f} m.\n")
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, 'w') as f:
    f.write(text)
  print(text)


if __name__ == '__main__':
  main()
