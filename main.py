"""The main job on the synthetic default: generate scenes, build batches, plan, plot.

Run: python main.py --out runs/main   (or: make main)

Writes PNGs of scenes and samples under --out and prints a summary table. Training and
evaluation join this job as they land (see the issues).
"""
import argparse
import os
import time

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from configs import default as default_config  # noqa: E402
from jaxplan.batch import collate  # noqa: E402
from jaxplan.data.features import FeatureConfig, make_samples  # noqa: E402
from jaxplan.data.synthetic import generate_scene  # noqa: E402
from jaxplan.eval.plots import plot_sample, plot_scene  # noqa: E402
from jaxplan.planner import PlannerConfig, plan  # noqa: E402


def main():
  ap = argparse.ArgumentParser(description=__doc__)
  ap.add_argument('--out', default='runs/main')
  ap.add_argument('--num_scenes', type=int, default=24)
  ap.add_argument('--seed', type=int, default=0)
  args = ap.parse_args()
  os.makedirs(args.out, exist_ok=True)
  cfg = default_config.get_config()
  fcfg = FeatureConfig.from_config(cfg.data)
  pcfg = PlannerConfig.from_config(cfg.planner)

  t0 = time.perf_counter()
  scenes = [generate_scene(args.seed + i, **cfg.data.synthetic)
            for i in tqdm(range(args.num_scenes), desc='scenes')]
  t_gen = time.perf_counter() - t0
  t0 = time.perf_counter()
  samples = [s for sc in tqdm(scenes, desc='features') for s in make_samples(sc, fcfg)]
  t_feat = time.perf_counter() - t0
  batch = collate(samples)

  fig, axes = plt.subplots(2, 3, figsize=(15, 10))
  for ax, sc in zip(axes.flat, scenes):
    plot_scene(sc, ax=ax)
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, 'scenes.png'), dpi=90)
  plt.close(fig)

  # Planner demo: the logged futures of the agents as a single (oracle) prediction, M = 1.
  b = min(32, batch.batch_size)
  sub = jax.tree_util.tree_map(lambda x: x[:b], batch)
  weights = {k: jnp.float32(v) for k, v in {**cfg.planner.default_weights,
                                           **cfg.planner.fixed_weights}.items()
             if k in pcfg.terms}
  speed0 = jnp.hypot(sub.agents[:, 0, -1, 3], sub.agents[:, 0, -1, 4])
  ev_state = jnp.stack([jnp.zeros(b), jnp.zeros(b), jnp.zeros(b), speed0], -1)
  t_len = sub.future.shape[2]
  plan_fn = jax.jit(lambda: plan(
      ev_state, jnp.zeros((b, t_len, 2)), sub.future[:, None, 1:, :, :3], sub.agents_size[:, 1:],
      sub.future_valid[:, 1:, 0] & sub.agents_valid[:, 1:, -1], sub.route, sub.speed_limit,
      weights, cfg=pcfg, ev_size=sub.agents_size[:, 0], iterations=cfg.planner.test.iterations,
      step_size=cfg.planner.test.step_size, tol=cfg.planner.test.tol))
  res = jax.block_until_ready(plan_fn())
  t0 = time.perf_counter()
  res = jax.block_until_ready(plan_fn())
  t_plan = time.perf_counter() - t0
  l2 = np.linalg.norm(np.asarray(res.states[:, :, :2] - sub.future[:, 0, :, :2]), axis=-1)
  fig, axes = plt.subplots(1, 3, figsize=(18, 6))
  for ax, i in zip(axes, range(0, b, max(1, b // 3))):
    plot_sample(sub, ax=ax, index=i, plan=np.asarray(res.states[i]),
                title=f'sample {i}: plan (red) vs log (dashed), L2@5s {l2[i, -1]:.1f} m')
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, 'samples.png'), dpi=90)
  plt.close(fig)

  rows = [('scenes generated', f'{len(scenes)}', f'{len(scenes) / t_gen:.1f} scenes/s'),
          ('samples built', f'{len(samples)}', f'{len(samples) / t_feat:.1f} samples/s'),
          ('plans (test setting, M=1)', f'{b}', f'{t_plan * 1e3 / b:.1f} ms/plan'),
          ('plan L2 to log @1/3/5 s', f'{l2[:, 9].mean():.2f} / {l2[:, 29].mean():.2f} / '
           f'{l2[:, 49].mean():.2f} m', '')]
  w = max(len(r[0]) for r in rows)
  print('\n' + '\n'.join(f'{a:<{w}}  {b_:>22}  {c}' for a, b_, c in rows))
  print(f'\nwrote {args.out}/scenes.png and {args.out}/samples.png')


if __name__ == '__main__':
  main()
