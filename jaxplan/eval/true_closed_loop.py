"""Closed loop against the true distribution of the future (synthetic scenes with re-draws).

Open loop, the truth given the past is J re-draws of the future (`future_seed`). In closed loop
the EV re-plans every 0.1 s, and by then the agents have revealed part of their future: the
true distribution at step t is the draws *given everything observed up to t*. This module
approximates it the way approximate Bayesian computation does: of the J draws, keep the M whose
agents moved most like the observed ones from the scene's "now" to t (smallest maximum distance
over the non-EV agents and steps), ties kept in draw order. At "now" every draw ties, so the M
are the first M draws (independent samples of the prior); once the risk agent has shown its
mode, the M are the draws of that mode and timing nearest the observed one. With J = 2-3 M this
is a kernel estimate of the posterior, not the exact one (it keeps M draws even where fewer
share the observed mode); the report says so.

Only for log replay: replayed agents follow the log, which the generator made reacting to the
*logged* EV, and so do the draws; reactive agents (`agents='idm'`) react to the simulated EV,
which no draw knows.

Rows (`KINDS`): 'cvar' plans against the M nearest draws with CVaR, 'one' against the nearest
one, 'medoid' against the medoid of the M, 'oracle' against the log's own future (exact in log
replay). Every row plans from zero initial controls with the same weights, so only the futures
differ (as bench/cvar.py's open-loop rows).

    fn = plan_fn(draws, 'cvar', 10, fcfg, weights, planner_cfg, settings)
    episodes = closed_loop.simulate(fn, scenes, fcfg, ClosedLoopConfig())
"""
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.data.features import Frame, _states, select_agents
from jaxplan.eval.baselines import medoid
from jaxplan.model import ev_state
from jaxplan.planner import plan
from jaxplan.scene import HEADING, X, Y

KINDS = ('cvar', 'one', 'medoid', 'oracle')


def plan_against(batch, futures, weights, planner_cfg, settings, u0=None):
  """The planner's result (PlanResult) for the EV of `batch` against futures [B, M, A, T, >=3]
  (EV frame; slot 0, the EV, is ignored) from u0 [B, T, 2] (default zeros), with `weights`
  {term: value}, planner_cfg (PlannerConfig) and settings (SolverSettings)."""
  if u0 is None:
    u0 = jnp.zeros(batch.future.shape[:1] + (batch.future.shape[2], 2))
  return plan(ev_state(batch), u0, futures[:, :, 1:, :, :3], batch.agents_size[:, 1:],
              batch.agents_valid[:, 1:, -1], batch.route, batch.speed_limit, weights,
              cfg=planner_cfg, ev_size=batch.agents_size[:, 0],
              iterations=settings.iterations, step_size=settings.step_size, tol=settings.tol,
              adaptive=settings.adaptive, track_best=settings.track_best)


def deviation(draw, sim, t) -> float:
  """The largest distance (m) between a draw's and the simulated scene's non-EV agents over
  steps sim.current_index..t (where both are valid); the EV is left out (it is simulated)."""
  if draw.tracks.shape[0] != sim.tracks.shape[0]:
    raise ValueError(f'{draw.scenario_id}: {draw.tracks.shape[0]} tracks, the simulated scene '
                     f'{sim.tracks.shape[0]}: not a draw of this scene')
  t0 = sim.current_index
  others = np.delete(np.arange(sim.tracks.shape[0]), sim.sdc_index)
  d = np.linalg.norm(draw.tracks[others, t0:t + 1][..., [X, Y]]
                     - sim.tracks[others, t0:t + 1][..., [X, Y]], axis=-1)
  ok = draw.valid[others, t0:t + 1] & sim.valid[others, t0:t + 1]
  return float(np.where(ok, d, 0.0).max(initial=0.0))


def nearest_draws(draws, sim, t, m) -> np.ndarray:
  """Indices [m] of the m draws with the smallest `deviation` up to step t (stable: ties in
  draw order)."""
  if m > len(draws):
    raise ValueError(f'{m} samples asked of {len(draws)} draws')
  dev = np.array([deviation(d, sim, t) for d in draws])
  return np.argsort(dev, kind='stable')[:m]


def draw_futures(draws, sim, t, fcfg) -> np.ndarray:
  """The futures [len(draws), A, T, 5] (x, y, heading, vx, vy in the simulated EV's frame at
  step t) of the agents the simulated scene's Sample at t holds (the EV, then the
  `select_agents` order; empty slots zero), taken from each draw. An agent's steps where the
  draw has no valid state (it left, or the draw's log ended) hold its last valid state."""
  ev = sim.tracks[sim.sdc_index, t]
  frame = Frame(ev[X], ev[Y], ev[HEADING])
  rows = np.r_[sim.sdc_index, select_agents(sim, t, fcfg.num_agents)]
  out = np.zeros((len(draws), fcfg.num_agents + 1, fcfg.future, 5))
  for k, d in enumerate(draws):
    steps = np.arange(t, t + fcfg.future + 1)                  # now, then the future
    steps = np.minimum(steps, d.num_steps - 1)
    tr = d.tracks[rows][:, steps]                              # [R, T + 1, 10]
    ok = d.valid[rows][:, steps] & (np.arange(t, t + fcfg.future + 1) < d.num_steps)
    ok[:, 0] = True                                            # hold from the observed now
    tr[:, 0] = sim.tracks[rows, t]
    last = np.maximum.accumulate(np.where(ok, np.arange(ok.shape[1]), 0), axis=1)
    held = np.take_along_axis(tr, last[..., None], axis=1)[:, 1:]
    out[k, :len(rows)] = _states(frame, np.nan_to_num(held))
  return out


def plan_fn(draws, kind: str, num_samples: int, fcfg, weights, planner_cfg, settings):
  """A `closed_loop.simulate` plan_fn (observes_world) planning against the true draws:
  draws[i] the J draws (Scenes) of episode i; kind in KINDS; num_samples M (1 for 'one' and
  'oracle'). Returns plans [B, T, 4]."""
  if kind not in KINDS:
    raise ValueError(f'true_closed_loop.plan_fn: kind must be one of {KINDS}, got {kind!r}')
  m = 1 if kind in ('one', 'oracle') else num_samples
  program = jax.jit(lambda batch, futures: plan_against(batch, futures, weights, planner_cfg,
                                                        settings).states)

  def fn(batch, step, world):
    fut = np.zeros((len(world), m, fcfg.num_agents + 1, fcfg.future, 5), np.float32)
    for i, w in enumerate(world):
      if w is None:
        continue
      sim, t = w
      chosen = [sim] if kind == 'oracle' else [draws[i][j] for j in
                                               nearest_draws(draws[i], sim, t, m)]
      fut[i] = draw_futures(chosen, sim, t, fcfg)
    if kind == 'medoid':
      valid = np.asarray(batch.agents_valid[:, :, -1:]) & np.ones(fut.shape[2:4], bool)
      pick = np.asarray(medoid(jnp.asarray(fut), jnp.asarray(valid)))
      fut = fut[np.arange(len(fut)), pick][:, None]
    return program(jax.tree.map(jnp.asarray, batch), jnp.asarray(fut))
  fn.observes_world = True
  return fn
