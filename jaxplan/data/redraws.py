"""True re-draws of the future for held-out synthetic windows, cached with the split.

`generate_scene(seed, current_index=t, future_seed=j)` keeps the past of the log
`generate_scene(seed)` up to step t (the same random stream drives both until then) and draws
every decision after t again: J such draws are J samples of the true conditional distribution
of the future given the window's past. The window at the generator's `current_index` of each of
the split's first `num_scenes` scenes gets `num_draws` draws, featurised exactly like the split
(same agents, same EV frame: both are fixed by the past), and checked against the split's own
sample (identical history, or an error naming the scene).

Two kinds of draw (`ROUTES`): 'kept' re-draws every random decision after t, but a vehicle keeps
the junction choice it drew before t for a lane it has not entered yet (the simulator draws it
20 m ahead, and the past barely shows it): the spread of the future given the past *and* those
hidden choices. 'redrawn' draws those choices again too (`generate_scene(redraw_routes=True)`):
closer to the future given the observable past alone, which is all a predictor sees. On the
held-out synthetic split the log is as close to the 'redrawn' draws as one of them is to the
others (bench/results/predictor_quality.md): drawing the choices again does not contradict the
past, while it widens the true spread five-fold. 'drivers' also draws every other vehicle's
hidden driver parameters (desired speed, headway, accelerations, accepted gap: drawn once per
scene, shared by the log and the other kinds' draws) again from their prior
(`generate_scene(redraw_drivers=True)`): the prior ignores what the past reveals of them, so
these draws are wider than the future given the past, where 'redrawn' is narrower. The two
bracket it.

The cache file sits beside the split's pool folder; its key covers the draw counts, the feature and
generator configs and the generator's source code, so a changed generator never reuses old draws.
"""
import hashlib
import json
import multiprocessing as mp
import os
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from jaxplan.data.features import FeatureConfig, make_sample, prepare, window_indices
from jaxplan.data.synthetic import generate_scene, source_digest

ROUTES = ('kept', 'redrawn', 'drivers')


class Redraws(NamedTuple):
  index: np.ndarray          # [S] sample index of the window in the split's source
  future: np.ndarray         # [S, J, A, T, 5] true draws of the window's future (EV frame)
  future_valid: np.ndarray   # [S, J, A, T]
  history: np.ndarray        # [S, A, H, 5] the window's past (to check it against the source)


def scene_redraws(seed: int, fcfg: FeatureConfig, num_draws: int, synthetic: dict,
                  routes: str = 'kept'):
  """(window step t, log sample, future [J, A, T, 5], future_valid [J, A, T], windows in the
  scene) for the window at the generator's current_index of scene `seed`. synthetic: duration,
  current_index, warmup; routes: one of ROUTES."""
  if routes not in ROUTES:
    raise ValueError(f'true draws: routes must be one of {ROUTES}, got {routes!r}')
  kw = dict(duration=synthetic['duration'], warmup=synthetic['warmup'])
  t = int(synthetic['current_index'])
  log = generate_scene(seed, current_index=t, **kw)
  prep = prepare(log, fcfg)
  ref = make_sample(log, t, fcfg, prep, local_map=False)
  fut, ok = [], []
  for j in range(num_draws):
    s = make_sample(generate_scene(seed, current_index=t, future_seed=j,
                                   redraw_routes=routes != 'kept',
                                   redraw_drivers=routes == 'drivers', **kw), t, fcfg, prep,
                    local_map=False)
    if not (np.array_equal(s.agents, ref.agents) and np.array_equal(s.agents_valid,
                                                                    ref.agents_valid)):
      raise RuntimeError(f'synthetic scene {seed}: future draw {j} changed the past of the '
                         f'window at step {t} (the generator must keep it)')
    fut.append(s.future)
    ok.append(s.future_valid)
  return t, ref, np.stack(fut).astype(np.float32), np.stack(ok), len(window_indices(log, fcfg))


def _one(args):
  return scene_redraws(*args)


def _key(cfg, split, num_scenes, num_draws, routes) -> str:
  key = json.dumps({'split': split, 'scenes': num_scenes, 'draws': num_draws, 'routes': routes,
                    'features': repr(FeatureConfig.from_config(cfg.data)),
                    'synthetic': dict(cfg.data.synthetic), 'source': source_digest()},
                   sort_keys=True)
  return hashlib.sha1(key.encode()).hexdigest()[:10]


def split_redraws(cfg, split: str, pool_dir: str, num_scenes: int, num_draws: int,
                  workers: int = 1, progress: bool = True, routes: str = 'kept') -> Redraws:
  """J true draws for the first window of the split's first `num_scenes` scenes (<= 0: all);
  generated once into pool_dir/../redraws/ and reused (see the module docstring for the key and
  for `routes`, one of ROUTES)."""
  if num_draws < 2:
    raise ValueError(f'eval.true_draws must be >= 2 to describe a distribution, got {num_draws}')
  if routes not in ROUTES:
    raise ValueError(f'true draws: routes must be one of {ROUTES}, got {routes!r}')
  inp = cfg.input
  n, first = ((inp.train_scenes, inp.scene_seed) if split == 'train'
              else (inp.val_scenes, inp.val_seed))
  num_scenes = n if num_scenes <= 0 else min(num_scenes, n)
  # beside the split's folder, not in it (every .npz there is read as a sample shard)
  folder = os.path.join(os.path.dirname(os.path.normpath(pool_dir)), 'redraws')
  os.makedirs(folder, exist_ok=True)
  path = os.path.join(folder, f'{split}-{_key(cfg, split, num_scenes, num_draws, routes)}.npz')
  if os.path.exists(path):
    with np.load(path) as z:
      return Redraws(**{k: z[k] for k in Redraws._fields})
  fcfg = FeatureConfig.from_config(cfg.data)
  synthetic = dict(cfg.data.synthetic)
  jobs = [(first + i, fcfg, num_draws, synthetic, routes) for i in range(num_scenes)]
  if workers > 1:
    with mp.get_context('spawn').Pool(workers) as pool:
      out = list(tqdm(pool.imap(_one, jobs), total=len(jobs),
                      desc=f'true draws ({split}, {routes})', unit='scene',
                      disable=not progress))
  else:
    out = [_one(j) for j in tqdm(jobs, desc=f'true draws ({split}, {routes})', unit='scene',
                                 disable=not progress)]
  # every scene of a split has the same duration, so the same number of windows before it
  per_scene = out[0][4]
  first_t = fcfg.history - 1
  offsets = [(o[0] - first_t) // fcfg.window_stride for o in out]
  red = Redraws(index=np.array([i * per_scene + o for i, o in enumerate(offsets)], np.int64),
                future=np.stack([o[2] for o in out]), future_valid=np.stack([o[3] for o in out]),
                history=np.stack([o[1].agents for o in out]).astype(np.float32))
  tmp = f'{path}.{os.getpid()}.partial.npz'     # several processes may write it at once
  np.savez_compressed(tmp, **red._asdict())
  os.replace(tmp, path)
  return red


def val_redraws(cfg, source, routes: str = 'kept', progress: bool = True) -> Redraws:
  """The config's true draws (eval.true_draws for eval.true_draw_scenes scenes) of the val
  split `source`, of kind `routes`, checked against it."""
  e = cfg.eval
  red = split_redraws(cfg, 'val', source.directory, e.true_draw_scenes, e.true_draws,
                      workers=cfg.input.workers, progress=progress, routes=routes)
  check_against_source(red, source)
  return red


def check_against_source(red: Redraws, source, atol: float = 1e-4):
  """Raises ValueError if a window's history in `source` is not the one the draws were made for
  (a source built from other seeds or features)."""
  for i, idx in enumerate(red.index):
    if idx >= len(source):
      raise ValueError(f'true draws: window {i} is sample {idx}, but the split has '
                       f'{len(source)} samples')
    got = np.asarray(source[int(idx)]['agents'], np.float32)
    if got.shape != red.history[i].shape or not np.allclose(got, red.history[i], atol=atol):
      raise ValueError(f'true draws: the history of sample {idx} differs from the one its '
                       f'draws were made for (window {i}); the split and the draws disagree')
