"""Evaluation speed: open-loop scenes/s (jitted batched DDIM M=10 + test-setting planner +
metrics over the held-out split) and closed-loop scenes/s (re-observe, re-plan at 10 Hz).

Speed does not depend on the weights, so this uses a freshly initialised default model.
Run: python bench/eval.py   -> bench/results/eval.md
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from configs import default as default_config  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.data.features import FeatureConfig  # noqa: E402
from jaxplan.eval import baselines, closed_loop as cl, open_loop as ol  # noqa: E402
from jaxplan.eval.run import closed_loop_scenes  # noqa: E402
from jaxplan.train.state import build  # noqa: E402


def main():
  cfg = default_config.get_config()
  src = pipeline.make_source(cfg, 'val')
  model, state, _, _, _ = build(cfg, src)
  key = jax.random.key(0)
  rows = []
  for method in ('ours', 'dipp', 'ctrv'):
    fn = ol.make_evaluate_fn(model, cfg.eval.num_samples, cfg.eval.ddim_steps, method)
    t0 = time.perf_counter()
    ol.run_split(fn, state.params, src, cfg.eval.batch_size, key, max_batches=1)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ol.run_split(fn, state.params, src, cfg.eval.batch_size, key)
    dt = time.perf_counter() - t0
    rows.append(('open loop', method, len(src), cfg.eval.batch_size, f'{compile_s:.0f}',
                 f'{len(src) / dt:.1f}'))
    print(rows[-1], flush=True)
  scenes = closed_loop_scenes(cfg)
  fcfg = FeatureConfig.from_config(cfg.data)
  ccfg = cl.ClosedLoopConfig(horizon=cfg.eval.closed_loop.horizon)
  for method in ('ours', 'ctrv'):
    fn = cl.model_plan_fn(model, state.params, baselines.METHODS[method], key,
                          cfg.eval.num_samples, cfg.eval.ddim_steps)
    cl.simulate(fn, scenes[:1], fcfg, cl.ClosedLoopConfig(horizon=0.2))     # compile
    t0 = time.perf_counter()
    eps = cl.simulate(fn, scenes, fcfg, ccfg)
    dt = time.perf_counter() - t0
    steps = sum(e['steps'] for e in eps)
    rows.append(('closed loop', method, len(scenes), len(scenes), '-',
                 f'{len(scenes) / dt:.2f} ({steps / dt:.0f} scene-steps/s)'))
    print(rows[-1], flush=True)
  text = header('Evaluation speed')
  text += (f'Default config (M = {cfg.eval.num_samples}, {cfg.eval.ddim_steps} DDIM steps, '
           f'planner 50 GN iterations at step 0.2, tol 1e-2), untrained weights. Closed loop: '
           f'{ccfg.horizon} s episodes at 10 Hz (fewer if an episode ends early), all scenes '
           f'advanced together, one jitted batched call per step; features rebuilt with numpy.'
           f'\n\n')
  text += table(('mode', 'method', 'scenes', 'batch', 'compile s', 'scenes/s'), rows)
  write('bench/results/eval.md', text)


if __name__ == '__main__':
  main()
