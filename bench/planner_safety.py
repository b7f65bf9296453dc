"""Does the planner avoid what it sees? The planner against the *logged* future (a perfect
prediction, M = 1) on held-out synthetic windows (junctions and roads), for both safety gap
models ('frenet', the paper's corridor, and 'circles', ours), from zero and from the learned
initial controls, with the untrained default weights and with a trained model's weights, at
safety weights 10 (the paper's) and 50.

Per row: collision (oriented boxes), drove into an agent, drove into one avoidably (braking at
a_max from the first step would not have hit it), reversing (a planned speed < -0.1 m/s), min
planned speed, progress (planned distance over the log's, median), convergence, and the class of
every drove-into collision:

- unavoidable: braking at a_max from the first step drives into an agent too;
- unseen: the safety term saw no gap to that agent at any of its rows up to the collision
  (frenet: never in the corridor ahead at a key time; circles: beyond its reach);
- between rows: seen, but the collision falls between two safety rows;
- not converged: the solver stopped at its iteration limit;
- cost traded: seen and converged: the safety weight lost against the rest of the cost.

Run: python bench/planner_safety.py [--trained runs/synthetic] -> bench/results/planner_safety.md
(--trained: a workdir of `python train.py --config configs/synthetic.py`; trained there first
when it has no checkpoint.)
"""
import argparse
import collections
import dataclasses
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from bench.common import header, table, write  # noqa: E402
from configs import synthetic as synthetic_config  # noqa: E402
from jaxplan.data import pipeline  # noqa: E402
from jaxplan.eval import baselines, metrics as M  # noqa: E402
from jaxplan.model import constant_weights, ev_state  # noqa: E402
from jaxplan.planner import cvar  # noqa: E402
from jaxplan.planner.costs import _safety_rows  # noqa: E402
from jaxplan.planner.frenet import project  # noqa: E402
from jaxplan.planner.problem import make_context  # noqa: E402
from jaxplan.train.checkpoint import load_trained  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLASSES = ('unavoidable', 'unseen', 'between rows', 'not converged', 'cost traded')


# Test-setting solvers: the config's fixed-step Gauss-Newton (DIPP's), and with --adaptive its
# Levenberg-Marquardt step control (`gauss_newton.solve(adaptive=True)`) at the config's step
# and at full steps.
SOLVERS = {'gn': {}, 'lm': {'adaptive': True}, 'lm α=1': {'adaptive': True, 'step_size': 1.0}}


def variant(model, safety: str, weights: str, safety_weight: float, config, solver='gn'):
  """The model with the planner's gap model and weights set: 'default' (config's constant
  weights) or 'trained' (the weight MLP's), the fixed safety weight at safety_weight, and the
  test-setting solver (SOLVERS)."""
  planner = dataclasses.replace(model.planner, safety=safety)
  model = dataclasses.replace(model, test=model.test._replace(**SOLVERS[solver]))
  if weights == 'default':
    w = dict(constant_weights(config))
    w['safety'] = safety_weight
    return dataclasses.replace(model, planner=planner, fixed_weights=tuple(sorted(w.items())))
  fixed = dict(model.net.cfg.fixed_weights)
  fixed['safety'] = safety_weight
  net = dataclasses.replace(model.net, cfg=dataclasses.replace(
      model.net.cfg, fixed_weights=tuple(sorted(fixed.items()))))
  return dataclasses.replace(model, net=net, planner=planner, fixed_weights=None)


def seen_gaps(planner, plan, batch, logged):
  """([B, N, rows] the gap the planner's safety term sees to each agent alone at its rows,
  the rows' 0-based steps): for the class 'unseen'."""
  cfg = planner
  idx = _safety_rows(cfg, plan.shape[1], 1)

  def gap_to(st, agents, size, valid, route, evs):
    ctx = make_context(jnp.zeros(4), evs, route, 0.0, agents[None], size, valid, cfg)
    if cfg.safety == 'circles':
      return cvar.circle_gaps(st, ctx, idx, cfg.circle_margin)[:, 0]
    pr = project(st[:, :2], route)
    return cvar.safety_gaps(st[:, :2], pr.s, pr.l, ctx, idx, cfg.lateral_margin,
                            cfg.safety_margin)[:, 0]

  def one(p, agents, size, valid, route, evs):
    alone = jnp.eye(valid.shape[0], dtype=bool) & valid[None]           # [N, N]: agent n only
    return jax.vmap(lambda v: gap_to(p[jnp.asarray(idx)], agents, size, v, route, evs))(alone)
  return jax.vmap(one)(plan, logged[:, 0, 1:, :, :3], batch.agents_size[:, 1:],
                       batch.agents_valid[:, 1:, -1], batch.route, batch.agents_size[:, 0]), idx


def learned_u0(model, params, batch, key):
  """ours' initial controls [B, T, 2]: the control MLP on the medoid of M = 10 samples."""
  actions, states = baselines.sample_futures(model, params, batch, key, 10, 10)
  return baselines._ours_u0(model, params, actions, states, batch)


def evaluate_row(model, params, batch, u0):
  """Per-window outcome of one bench row on one batch from initial controls u0 (jit me)."""
  logged = baselines.logged_future(batch)
  res = baselines._plan_states(model, params, batch, logged, u0)
  plan = res.states
  ev0 = ev_state(batch)
  sa_valid = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
  ev_size, ag, ag_size = batch.agents_size[:, 0], batch.future[:, 1:], batch.agents_size[:, 1:]
  hit, first = M.collision(plan, ev_size, ag, ag_size, sa_valid, 'box')
  into = M.collision_ahead(plan, ev_size, ag, ag_size, sa_valid)
  avoidable = M.drove_into_avoidable(plan, ev0, ev_size, ag, ag_size, sa_valid,
                                     model.planner.dt, model.planner.max_accel)
  start = jnp.zeros_like(plan[:, :1, :3])
  vmin, _ = M.min_speed(jnp.concatenate([start, plan[..., :3]], 1),
                        jnp.ones((plan.shape[0], plan.shape[1] + 1), bool), model.planner.dt)
  path = lambda xy: jnp.sum(jnp.linalg.norm(jnp.diff(jnp.concatenate(
      [jnp.zeros_like(xy[:, :1]), xy], 1), axis=1), axis=-1), -1)
  ok = batch.future_valid[:, 0]
  log_xy = jnp.where(ok[..., None], batch.future[:, 0, :, :2], 0.0)
  log_len = jnp.where(ok.all(-1), path(log_xy), jnp.nan)
  # which agent was hit first, and did the safety term see it before the collision?
  hits = M._box_hits(plan, ev_size, ag, ag_size) & sa_valid                 # [B, N, T]
  agent = jnp.argmax(jnp.any(hits & (jnp.arange(hits.shape[-1]) == first[:, None, None]), -1), -1)
  gaps, idx = seen_gaps(model.planner, plan, batch, logged)                 # [B, N, rows]
  g = jnp.take_along_axis(gaps, agent[:, None, None], 1)[:, 0]              # [B, rows]
  rows = jnp.asarray(idx)[None]
  seen = jnp.any((g > 0) & (rows <= first[:, None] + 2), -1)
  at_row = jnp.any((g > 0) & (jnp.abs(rows - first[:, None]) <= 2), -1)   # near the collision
  return dict(collision=hit, into=into, avoidable=avoidable, min_speed=vmin,
              reversing=vmin < M.REVERSING_SPEED, progress=path(plan[..., :2]) / log_len,
              converged=res.converged, seen=seen, at_row=at_row)


def classify(r) -> list:
  """The class (CLASSES) of every drove-into window of one row's outcome arrays."""
  out = []
  for i in np.flatnonzero(r['into']):
    if not r['avoidable'][i]:
      out.append('unavoidable')
    elif not r['seen'][i]:
      out.append('unseen')
    elif not r['at_row'][i]:
      out.append('between rows')
    elif not r['converged'][i]:
      out.append('not converged')
    else:
      out.append('cost traded')
  return out


def run_rows(model, params, src, rows, batch_size, key):
  results = {}
  batches = [(jax.tree.map(jnp.asarray, pipeline.to_batch(a)), v)
             for a, v in pipeline.eval_batches(src, batch_size)]
  sample = jax.jit(lambda p, b: learned_u0(model, p, b, key))
  u0 = {'learned': [sample(params, b) for b, _ in tqdm(batches, desc='initial controls')]}
  u0['zero'] = [jnp.zeros_like(u) for u in u0['learned']]
  for safety, init, weights, sw, solver in rows:
    m = variant(model, safety, weights, sw, CONFIG, solver)
    fn = jax.jit(lambda p, b, u, m=m: evaluate_row(m, p, b, u))
    acc = collections.defaultdict(list)
    for (batch, valid), u in tqdm(list(zip(batches, u0[init])),
                                  desc=f'{safety} {init} {weights} w={sw:g}', leave=False):
      out = jax.device_get(fn(params, batch, u))
      for k, v in out.items():
        acc[k].append(np.asarray(v)[np.asarray(valid)])
    results[(safety, init, weights, sw, solver)] = {k: np.concatenate(v)
                                                    for k, v in acc.items()}
  return results


def report(results, n_windows, trained_note) -> str:
  pct = lambda x: f'{100 * np.mean(x):.1f}'
  cols = ('safety', 'solver', 'init', 'weights', 'w_safety', 'collision %', 'drove into %',
          'avoidable into %', 'reversing %', 'min speed m/s', 'progress (median, of log)',
          'converged %', 'drove-into classes')
  lines = []
  for (safety, init, weights, sw, solver), r in results.items():
    cls = collections.Counter(classify(r))
    lines.append((safety, solver, init, weights, f'{sw:g}', pct(r['collision']), pct(r['into']),
                  pct(r['avoidable']), pct(r['reversing']), f"{np.min(r['min_speed']):.2f}",
                  f"{np.nanmedian(r['progress']):.2f}", pct(r['converged']),
                  ', '.join(f'{c} {cls[c]}' for c in CLASSES if cls[c]) or '–'))
  text = header('Planner safety against the logged future')
  text += (f'{n_windows} held-out synthetic windows (configs/synthetic.py validation seeds, '
           'junctions and roads); the planner plans against the logged future of the '
           'surrounding agents (M = 1, invalid logged steps hold the last valid state), test '
           f'setting (50 GN iterations, the best iterate; solver gn: the fixed step of DIPP, lm: with '
           f'Levenberg-Marquardt step control). {trained_note}\n\n')
  text += table(cols, lines)
  text += ('\nClasses of drove-into collisions (first matching): unavoidable (braking at a_max '
           'from the first step hits an agent too), unseen (the safety term saw no gap to the '
           'hit agent at any of its rows up to the collision), between rows, not converged, '
           'cost traded (seen and converged: the weight lost against the rest of the cost).\n')
  return text


CONFIG = None


def main():
  global CONFIG
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--trained', default=os.path.join(ROOT, 'runs', 'synthetic'))
  ap.add_argument('--scenes', type=int, default=120, help='held-out scenes (3 windows each)')
  ap.add_argument('--batch_size', type=int, default=40)
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'planner_safety.md'))
  ap.add_argument('--safety', default='frenet,circles', help='gap models of the rows')
  ap.add_argument('--circle_margin', type=float, default=None,
                  help="the circles term's clearance beyond contact (m; default the config's)")
  ap.add_argument('--seed', type=int, default=0,
                  help="the trained run's config.seed (a predictor_quality.py run of seed 1: 1)")
  ap.add_argument('--adaptive', action='store_true',
                  help="also the circles rows with Levenberg-Marquardt step control (SOLVERS)")
  args = ap.parse_args()
  cfg = synthetic_config.get_config()
  cfg.input.val_scenes = args.scenes
  cfg.seed = args.seed                   # the model's seed: the held-out windows do not depend on it
  CONFIG = cfg
  src = pipeline.make_source(cfg, 'val')
  if not os.path.isdir(os.path.join(args.trained, 'checkpoints')):
    print(f'{args.trained}: no trained run; training configs/synthetic.py there (~10-70 min)')
    subprocess.run([sys.executable, 'train.py', '--config', 'configs/synthetic.py',
                    '--workdir', args.trained], cwd=ROOT, check=True)
  model, params, step = load_trained(cfg, args.trained, src)
  if args.circle_margin is not None:
    model = dataclasses.replace(model, planner=dataclasses.replace(
        model.planner, circle_margin=args.circle_margin))
  rows = [(s, i, w, sw, 'gn') for s in args.safety.split(',') for w in ('default', 'trained')
          for i in ('zero', 'learned') for sw in (10.0, 50.0)]
  if args.adaptive:
    rows += [('circles', i, w, sw, solver) for solver in ('lm', 'lm α=1')
             for w in ('default', 'trained') for i in ('zero', 'learned') for sw in (10.0, 50.0)]
  results = run_rows(model, params, src, rows, args.batch_size, jax.random.key(0))
  note = (f'Learned initial controls and trained weights: {args.trained} at step {step}; '
          'default weights: configs/default.py planner.default_weights; circles margin '
          f'{model.planner.circle_margin:g} m.')
  text = report(results, len(src), note)
  write(args.out, text)
  print(text)


if __name__ == '__main__':
  main()
