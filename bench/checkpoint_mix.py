"""Would the predictor be better evaluated nearer its pre-training's end? Weight-space mixes of a
finished joint run's two kept checkpoints, validated as training validates, no training:

  python bench/checkpoint_mix.py --lever joint_noise4_pre13600_ema --seeds 0,1,2 \
      [--alphas 0,0.3,0.5,1] [--workdir runs/predictor_quality] \
      [--out bench/results/checkpoint_mix.md]

For each alpha the predictor's groups are alpha * (the end of pre-training) + (1 - alpha) * (the
end of the joint stage), each the run's evaluation parameters (its moving average where it keeps
one: `load_trained`); the planner's groups (step.PLANNER_GROUPS: the control MLP and the
cost weights) are the end's. alpha 0 is the run itself (its validation is reproduced); alpha 1
is the pre-trained predictor under the jointly trained planner. A longer moving average of the
predictor alone, kept across the joint stage, would give a mix between these: the table says
what such an average could buy before it is trained (at decay d over J joint steps, the
pre-training's end keeps a weight of about d^J).
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

from bench.common import across_seeds, fmt, header, table, write  # noqa: E402
from bench.predictor_quality import lever_config, run_hash  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402
from jaxplan.train.loop import make_validation  # noqa: E402
from jaxplan.train.step import PLANNER_GROUPS, check_planner_groups, top_group  # noqa: E402

KEYS = (('min_ade', 'minADE m'), ('min_fde', 'minFDE m'),
        ('true_redrawn_coverage', 'coverage (r)'), ('true_redrawn_precision', 'precision (r)'),
        ('true_redrawn_diversity_ratio', 'ratio (r)'),
        ('true_drivers_diversity_ratio', 'ratio (d)'),
        ('true_redrawn_energy_score', 'energy score (r) m'),
        ('plan_l2_5s', 'plan L2 at 5 s m'), ('collision', 'collision'))


def mix_predictor(pre, end, alpha: float):
  """Parameters whose predictor groups are alpha * pre + (1 - alpha) * end and whose planner
  groups (PLANNER_GROUPS) are end's. pre, end: the same parameter tree."""
  check_planner_groups(end, 'mix_predictor')
  return jax.tree_util.tree_map_with_path(
      lambda path, p, e: e if top_group(path) in PLANNER_GROUPS else alpha * p + (1 - alpha) * e,
      pre, end)


def run_mixes(size: str, lever: str, seed: int, workroot: str, alphas) -> list:
  """[validation metrics] of each alpha for one finished run of `lever`."""
  cfg = lever_config(size, lever, seed)
  wd = os.path.join(workroot, size, f'{lever}-s{seed}-{run_hash(cfg)}')
  pre_step, end_step = cfg.train.pretrain_steps, cfg.train.num_steps
  if pre_step >= end_step:
    raise SystemExit(f'{lever}: not a joint lever (no joint stage to mix with)')
  kept = {s for s in (pre_step, end_step)
          if os.path.isdir(os.path.join(wd, 'checkpoints', str(s)))}
  if kept != {pre_step, end_step}:
    raise SystemExit(f'{wd}: needs checkpoints at steps {pre_step} and {end_step}, has '
                     f'{sorted(kept)} of them (run the lever first: bench/predictor_quality.py)')
  src = pipeline.make_source(cfg, 'val', progress=False)
  _, pre, _ = load_trained(cfg, wd, src, step=pre_step)
  model, end, _ = load_trained(cfg, wd, src, step=end_step)
  validation = make_validation(cfg, model, src)          # as training validates
  out = []
  for a in alphas:
    m = validation(mix_predictor(pre, end, a))
    out.append({k: float(v) for k, v in m.items()})
    print(f'seed {seed} alpha {a}: ' + ', '.join(f'{k} {out[-1][k]:.4f}' for k, _ in KEYS
                                                   if k in out[-1]), flush=True)
  return out


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--lever', default='joint_noise4_pre13600_ema')
  ap.add_argument('--size', default='full', choices=('default', 'full', 'smoke'))
  ap.add_argument('--seeds', default='0,1,2')
  ap.add_argument('--alphas', default='0,0.3,0.5,1')
  ap.add_argument('--workdir', default=os.path.join(ROOT, 'runs', 'predictor_quality'))
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'checkpoint_mix.md'))
  args = ap.parse_args()
  seeds = [int(s) for s in args.seeds.split(',')]
  alphas = [float(a) for a in args.alphas.split(',')]
  if alphas[0] != 0:
    alphas = [0.0] + alphas                            # the run itself: the paired baseline
  runs = [run_mixes(args.size, args.lever, s, args.workdir, alphas) for s in seeds]
  rows = []
  for i, a in enumerate(alphas):
    cells = [fmt(*across_seeds([r[i][k] for r in runs])[:2]) for k, _ in KEYS]
    rows.append([f'{a:g}'] + cells)
  diffs = []
  for i, a in enumerate(alphas[1:], 1):
    cells = []
    for k, _ in KEYS:
      d = [r[i][k] - r[0][k] for r in runs]
      better = sum(x < 0 for x in d)
      cells.append(f'{fmt(*across_seeds(d)[:2])} ({better}/{len(d)} lower)')
    diffs.append([f'{a:g} - 0'] + cells)
  per_seed = [[str(s), f'{a:g}'] + [f'{r[i][k]:.3f}' for k, _ in KEYS]
              for s, r in zip(seeds, runs) for i, a in enumerate(alphas)]
  cfg = lever_config(args.size, args.lever, seeds[0])
  text = header('Weight mixes of the pre-training\'s end and the joint stage\'s end')
  text += (f'Lever `{args.lever}` (size {args.size}), seeds {seeds}: the predictor\'s groups '
           f'alpha * (step {cfg.train.pretrain_steps}) + (1 - alpha) * (step '
           f'{cfg.train.num_steps}), each the run\'s evaluation parameters (its moving average: '
           f'train.ema_decay {cfg.train.ema_decay}); the control MLP and the cost weights from '
           'the end. Validation as training validates it (the same samples\' key). Mean ± '
           't-interval over the seeds.\n\n')
  text += table(('alpha',) + tuple(n for _, n in KEYS), rows)
  text += '\nPaired against alpha 0 (the run itself):\n\n'
  text += table(('difference',) + tuple(n for _, n in KEYS), diffs)
  text += '\nPer seed:\n\n'
  text += table(('seed', 'alpha') + tuple(n for _, n in KEYS), per_seed)
  write(args.out, text)


if __name__ == '__main__':
  main()
