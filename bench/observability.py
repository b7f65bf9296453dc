"""What the agents a predictor does not observe contribute to the observed agents' futures.

  python bench/observability.py [--scenes 40] [--draws 10] [--out bench/results/observability.md]

A predictor sees the EV and its data.num_agents nearest agents at "now"; a synthetic scene holds
more (the simulator drives all of them), and the unobserved ones lead, block and yield to the
observed ones. The true draws (predictor_quality.md, predictor_errors.md) know every agent, so
their spread and their conditional mean are those given the *whole* past, which no predictor
of the observed agents is given. This bench reruns each true draw with the unobserved agents
taken out of the simulation at now (`generate_scene(hidden=...)`: from then on nobody sees
them), on the first window of held-out scenes, and reports per observed agent, by speed at now:

- how far the conditional mean of the observed agents' futures (over J draws) moves when the
  unobserved agents are taken out (the mean ADE between the two conditional means), and
- the ADE of each conditional mean, and of one draw, against the logged future.

Taking the agents out is a counterfactual, not the future given the observed past (which
marginalises the unobserved agents' states instead): its shift is a measure of their influence,
of the information the predictor's input lacks, not a floor.
"""
import argparse
import multiprocessing
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from bench.predictor_errors import SPEEDS  # noqa: E402
from configs import synthetic as synthetic_config  # noqa: E402
from jaxplan.data.features import select_agents  # noqa: E402
from jaxplan.data.redraws import ROUTES  # noqa: E402
from jaxplan.data.synthetic import generate_scene  # noqa: E402
from jaxplan.scene import VX, VY, X, Y  # noqa: E402


def scene_influence(seed: int, num_agents: int, future: int, draws: int, synthetic: dict):
  """For the window at the generator's current step of scene `seed`: per observed agent (the
  EV's num_agents nearest at now, the EV left out), its speed at now, the number of
  unobserved agents, and for each kind of draw in ROUTES, with all agents and with the
  unobserved taken out: the draws' future xy [J, K, T, 2] and validity [J, K, T], with the
  log's [K, T, 2] and [K, T]."""
  t = int(synthetic['current_index'])
  kw = dict(duration=synthetic['duration'], warmup=synthetic['warmup'], current_index=t)
  log = generate_scene(seed, **kw)
  obs = select_agents(log, t, num_agents)
  seen = set(obs.tolist()) | {log.sdc_index}
  hidden = tuple(int(a) for a in np.flatnonzero(log.valid[:, t]) if a not in seen)
  fut = slice(t + 1, t + 1 + future)
  out = dict(speed=np.hypot(log.tracks[obs, t, VX], log.tracks[obs, t, VY]),
             log=log.tracks[obs, fut][..., [X, Y]], log_valid=log.valid[obs, fut],
             num_hidden=len(hidden), draws={})
  for routes in ROUTES:
    for hide in (False, True):
      xy, ok = [], []
      for j in range(draws):
        s = generate_scene(seed, future_seed=j, redraw_routes=routes != 'kept',
                           redraw_drivers=routes == 'drivers', hidden=hidden if hide else (),
                           **kw)
        if not np.array_equal(s.tracks[:, :t + 1], log.tracks[:, :t + 1]):
          raise RuntimeError(f'synthetic scene {seed}: draw {j} ({routes}, hidden={hide}) '
                             'changed the past')
        xy.append(s.tracks[obs, fut][..., [X, Y]])
        ok.append(s.valid[obs, fut])
      out['draws'][routes, hide] = (np.stack(xy), np.stack(ok))
  return out


def _one(args):
  return scene_influence(*args)


def conditional_mean(xy, ok):
  """xy [J, K, T, 2], ok [J, K, T] -> the mean over valid draws [K, T, 2] and where any is
  valid [K, T]."""
  w = ok.astype(np.float64)[..., None]
  n = w.sum(0)
  return (xy * w).sum(0) / np.maximum(n, 1.0), n[..., 0] > 0


def ade(a, b, valid):
  """a, b [..., K, T, 2], valid [..., K, T] -> per-agent ADE [..., K] (nan where no step)."""
  err = np.linalg.norm(a - b, axis=-1)
  n = valid.sum(-1)
  return np.where(n > 0, (err * valid).sum(-1) / np.maximum(n, 1), np.nan)


def summarise(results):
  """Rows per (kind of draw, speed class): mean shift, ADE of the mean with and without the
  unobserved agents, and the ADE of one draw, each averaged over observed agents."""
  speed = np.concatenate([r['speed'] for r in results])
  cells = {}
  for routes in ROUTES:
    shift, m_all, m_hid, one_all, one_hid = [], [], [], [], []
    for r in results:
      (xa, oa), (xh, oh) = r['draws'][routes, False], r['draws'][routes, True]
      ma, va = conditional_mean(xa, oa)
      mh, vh = conditional_mean(xh, oh)
      lv = r['log_valid']
      shift.append(ade(ma, mh, va & vh & lv))
      m_all.append(ade(ma, r['log'], va & lv))
      m_hid.append(ade(mh, r['log'], vh & lv))
      one_all.append(np.nanmean(ade(xa, r['log'][None], oa & lv[None]), 0))
      one_hid.append(np.nanmean(ade(xh, r['log'][None], oh & lv[None]), 0))
    cols = [np.concatenate(c) for c in (shift, m_all, m_hid, one_all, one_hid)]
    for lo, hi in ((0.0, np.inf),) + SPEEDS:
      sel = (speed >= lo) & (speed < hi) & ~np.isnan(cols[0])
      cells[routes, (lo, hi)] = ([float(np.mean(c[sel])) if sel.any() else float('nan')
                                   for c in cols], int(sel.sum()))
  return cells


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--scenes', type=int, default=40)
  ap.add_argument('--draws', type=int, default=10)
  ap.add_argument('--workers', type=int, default=2)
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench/results/observability.md'))
  args = ap.parse_args(argv)
  cfg = synthetic_config.get_config()
  syn = dict(cfg.data.synthetic)
  jobs = [(cfg.input.val_seed + k, cfg.data.num_agents, cfg.data.future, args.draws, syn)
          for k in range(args.scenes)]
  with multiprocessing.get_context('spawn').Pool(args.workers) as pool:
    results = list(tqdm(pool.imap(_one, jobs), total=len(jobs), desc='scenes'))
  cells = summarise(results)
  hidden = np.array([r['num_hidden'] for r in results])
  classes = ((0.0, np.inf),) + SPEEDS
  names = ['all m/s'] + [f'[{lo:g}, {hi:g}) m/s' if np.isfinite(hi) else f'>= {lo:g} m/s'
                         for lo, hi in SPEEDS]
  rows = []
  for routes in ROUTES:
    for what, k in (('shift of the conditional mean', 0), ('mean vs log, all agents', 1),
                    ('mean vs log, unobserved out', 2), ('one draw vs log, all agents', 3),
                    ('one draw vs log, unobserved out', 4)):
      rows.append([f'{routes}: {what}'] + [f'{cells[routes, c][0][k]:.2f}' for c in classes])
  counts = [f'{names[i]} ({cells[ROUTES[0], c][1]} agents)' for i, c in enumerate(classes)]
  text = header('What the unobserved agents contribute to the observed agents\' futures')
  text += (f'\nThe first window of {args.scenes} held-out scenes of configs/synthetic.py '
           f'(seeds from {cfg.input.val_seed}), {args.draws} true draws of each kind, with all '
           f'agents and with the agents outside the EV\'s {cfg.data.num_agents} nearest at now '
           'taken out of the simulation from now on. Unobserved agents per scene: '
           f'{hidden.mean():.1f} on average (0 in {int((hidden == 0).sum())} scenes, '
           f'max {hidden.max()}). Each cell: per observed agent ADE (m) over the 5 s future, '
           'averaged over the agents of the speed class at now.\n\n')
  text += table(['draws: quantity'] + counts, rows) + '\n'
  write(args.out, text)


if __name__ == '__main__':
  main()
