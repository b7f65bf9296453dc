"""Data speed and checks: scenes generated per second, samples built per second, and the
multimodality / collision checks of the synthetic source.

Run: python bench/data.py [--scenes 200] [--collision_scenes 1000]   -> bench/results/data.md
"""
import argparse
import multiprocessing as mp
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from jaxplan.batch import collate  # noqa: E402
from jaxplan.data import sanity  # noqa: E402
from jaxplan.data.features import FeatureConfig, make_samples  # noqa: E402
from jaxplan.data.synthetic import generate_scene  # noqa: E402


def _collides(seed):
  return seed if sanity.ev_collision_steps(generate_scene(seed)) else None


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--scenes', type=int, default=200)
  ap.add_argument('--collision_scenes', type=int, default=1000,
                  help='seeds checked for a collision of the logged EV (all CPU cores)')
  ap.add_argument('--modes', type=int, default=60, help='junction scenes for the mode check')
  ap.add_argument('--out', default='bench/results/data.md')
  args = ap.parse_args()
  cfg = FeatureConfig()

  t0 = time.perf_counter()
  scenes = [generate_scene(s) for s in range(args.scenes)]
  t_gen = time.perf_counter() - t0
  t0 = time.perf_counter()
  samples = [x for sc in scenes for x in make_samples(sc, cfg)]
  t_feat = time.perf_counter() - t0
  t0 = time.perf_counter()
  samples_nolocal = [x for sc in scenes[:50] for x in make_samples(sc, cfg, local_map=False)]
  t_feat_nl = time.perf_counter() - t0
  t0 = time.perf_counter()
  for i in range(0, len(samples) - 31, 32):
    collate(samples[i:i + 32])
  t_col = time.perf_counter() - t0
  rows = [('generate scene (9.1 s, 10 Hz)', f'{args.scenes}', f'{args.scenes / t_gen:.1f} scenes/s'),
          ('Scene -> Samples (3 windows, with local lanes)', f'{len(samples)}',
           f'{len(samples) / t_feat:.1f} samples/s'),
          ('Scene -> Samples (graph only, no local lanes)', f'{len(samples_nolocal)}',
           f'{len(samples_nolocal) / t_feat_nl:.1f} samples/s'),
          ('collate 32 samples -> Batch', f'{len(samples) // 32}',
           f'{(len(samples) // 32) * 32 / max(t_col, 1e-9):.0f} samples/s')]
  text = header('Synthetic data benchmark')
  text += 'Single process (the CLI and converters parallelise over files with --workers).\n\n'
  text += table(('step', 'count', 'throughput'), rows)

  # Checks on the same scenes.
  coll = sum(bool(sanity.ev_collision_steps(s)) for s in scenes)
  over = sum(bool(sanity.overlaps_at(s, 0)) for s in scenes)
  kin = np.array([sanity.vehicle_kinematics(s) for s in scenes])
  layouts = {}
  for s in scenes:
    name = s.scenario_id.split('-')[1]
    layouts[name] = layouts.get(name, 0) + 1
  text += (f'\nOn these {args.scenes} scenes ({", ".join(f"{k} {v}" for k, v in sorted(layouts.items()))}): '
           f'EV collisions {coll}, agents overlapping at the first step {over}, max vehicle '
           f'|acc| {kin[:, 0].max():.2f} m/s^2, max |yaw rate| {kin[:, 1].max():.2f} rad/s.\n')
  with mp.get_context('spawn').Pool(os.cpu_count() or 1) as pool:
    bad = [s for s in pool.map(_collides, range(args.collision_scenes), chunksize=25)
           if s is not None]
  text += (f'\nLogged EV collisions over seeds 0..{args.collision_scenes - 1}: {len(bad)}'
           + (f' (seeds {bad[:10]})' if bad else '') + '.\n')
  modes = []
  for seed in range(args.modes):
    past, m = sanity.future_endpoint_modes(seed, num_futures=6,
                                           layout='junction4' if seed % 2 else 'tjunction')
    assert past
    modes.append(m)
  modes = np.array(modes)
  frac = float(np.mean(modes >= 2))
  ci = 1.96 * np.sqrt(frac * (1 - frac) / len(modes))
  text += (f'\nMultimodality: {args.modes} junction scenes (4-way and T), each re-simulated with '
           f'6 future seeds from the identical past (checked bit for bit): in **{frac:.0%} '
           f'(+-{ci:.0%})** of them some agent\'s final positions form >= 2 clusters more than '
           f'2 m apart (single linkage); mean number of clusters of the most multimodal agent '
           f'{modes.mean():.2f}.\n')
  write(args.out, text)


if __name__ == '__main__':
  main()
