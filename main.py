"""The main job: train configs/default.py briefly on synthetic scenes, then evaluate it open loop
and closed loop on held-out scenes, printing the paper's tables and writing the figures.

Run: python main.py --out runs/main   (or: make main). Re-running resumes / reuses the run.

Writes under --out: train/ (checkpoints, metrics.csv, TensorBoard, curves.png), eval/ (per-sample
CSVs, open_loop.md, closed_loop.md, results.json, Fig. 5 / Fig. 6-style PNGs) and scenes.png.
"""
import argparse
import os
import time

from absl import logging

from configs import default as default_config


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--out', default='runs/main')
  ap.add_argument('--steps', type=int, default=None, help='override train.num_steps')
  args = ap.parse_args()
  logging.set_verbosity(logging.WARNING)
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt

  from jaxplan.eval.plots import plot_scene
  from jaxplan.eval.run import closed_loop_scenes, evaluate
  from jaxplan.train.loop import train_and_evaluate

  cfg = default_config.get_config()
  if args.steps:
    cfg.train.num_steps = args.steps
    cfg.train.pretrain_steps = min(cfg.train.pretrain_steps, (2 * args.steps) // 3)
  os.makedirs(args.out, exist_ok=True)
  t0 = time.perf_counter()
  final, _ = train_and_evaluate(cfg, os.path.join(args.out, 'train'))
  t_train = time.perf_counter() - t0
  t0 = time.perf_counter()
  res = evaluate(cfg, os.path.join(args.out, 'train'), out=os.path.join(args.out, 'eval'))
  t_eval = time.perf_counter() - t0

  scenes = res.get('scenes') or closed_loop_scenes(cfg)
  fig, axes = plt.subplots(2, 3, figsize=(15, 10))
  for ax, sc in zip(axes.flat, scenes):
    plot_scene(sc, ax=ax)
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, 'scenes.png'), dpi=80)
  plt.close(fig)

  ol, cl = res['open_loop'].get('ours', {}), res['closed_loop'].get('ours', {})
  g = lambda d, k, s=1.0: f'{d[k][0] * s:.2f}' if k in d else '-'
  print(f"\ntrained {cfg.train.num_steps} steps in {t_train / 60:.1f} min; evaluated "
        f"{len(res['open_loop'])} methods in {t_eval / 60:.1f} min")
  print(f"ours: open-loop collision {g(ol, 'collision', 100)} %, L2@5s {g(ol, 'plan_l2_5s')} m, "
        f"minADE {g(ol, 'min_ade')} m; closed-loop success {g(cl, 'success', 100)} %")
  print('figures: ' + ', '.join(res['figures'] + [os.path.join(args.out, 'train', 'curves.png'),
                                                  os.path.join(args.out, 'scenes.png')]))


if __name__ == '__main__':
  main()
