"""Closed loop against the true distribution of the future (synthetic scenes with re-draws).

Open loop, the truth given the past is J re-draws of the future (`future_seed`). In closed loop
the EV re-plans every 0.1 s, and by then the agents have revealed part of their future: the
true distribution at step t is the draws *given everything observed up to t*. This module
estimates it by rejection, as approximate Bayesian computation does: a draw is kept while its
agents have stayed within `tolerance` (default 0.5 m) of the observed ones at every step from
the scene's "now" to t (`deviation`); the planner gets the first M kept draws (fewer: the rest
of the M sample slots are masked out, `sample_valid`, so CVaR's k = ceil(M_kept delta) counts
only them). Where no draw is kept the nearest one stands in. At "now" every draw is kept (an
independent sample of the prior); a risk agent that has started its dangerous mode rejects
every draw of the safe mode (and of a start or strength too far from the observed one), and
one still waiting rejects every draw that had it start earlier: the posterior, to the
tolerance and to J. (Keeping the M nearest draws instead would keep draws of the mode already
ruled out whenever fewer than M share the observed one.)

Only for log replay: replayed agents follow the log, which the generator made reacting to the
*logged* EV, and so do the draws; reactive agents (`agents='idm'`) react to the simulated EV,
which no draw knows.

Rows (`KINDS`): 'cvar' plans against the kept draws (at most M) with CVaR, 'one' against the
first kept one, 'medoid' against the medoid of the kept ones, 'oracle' against the log's own
future (exact in log replay). Every row plans from zero initial controls with the same
weights, so only the futures differ (as bench/cvar.py's open-loop rows).

    fn = plan_fn(draws, 'cvar', 10, fcfg, weights, planner_cfg, settings)
    episodes = closed_loop.simulate(fn, scenes, fcfg, ClosedLoopConfig())
"""
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.data.features import Frame, _states, select_agents
from jaxplan.model import ev_state
from jaxplan.planner import plan
from jaxplan.scene import HEADING, X, Y

KINDS = ('cvar', 'one', 'medoid', 'oracle')


def plan_against(batch, futures, weights, planner_cfg, settings, u0=None, sample_valid=None):
  """The planner's result (PlanResult) for the EV of `batch` against futures [B, M, A, T, >=3]
  (EV frame; slot 0, the EV, is ignored) from u0 [B, T, 2] (default zeros), with `weights`
  {term: value}, planner_cfg (PlannerConfig), settings (SolverSettings) and optional
  sample_valid [B, M] bool (masked samples never count)."""
  if u0 is None:
    u0 = jnp.zeros(batch.future.shape[:1] + (batch.future.shape[2], 2))
  return plan(ev_state(batch), u0, futures[:, :, 1:, :, :3], batch.agents_size[:, 1:],
              batch.agents_valid[:, 1:, -1], batch.route, batch.speed_limit, weights,
              cfg=planner_cfg, ev_size=batch.agents_size[:, 0],
              iterations=settings.iterations, step_size=settings.step_size, tol=settings.tol,
              adaptive=settings.adaptive, track_best=settings.track_best,
              sample_valid=sample_valid)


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


def consistent_draws(draws, sim, t, m, tolerance=0.5) -> np.ndarray:
  """Indices (at most m, draw order) of the draws whose `deviation` up to step t is within
  `tolerance` m; the nearest draw alone where none is."""
  dev = np.array([deviation(d, sim, t) for d in draws])
  kept = np.flatnonzero(dev <= tolerance)
  return kept[:m] if len(kept) else np.array([int(np.argmin(dev))])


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


def _medoid(futures, agents_valid):
  """Index of the medoid of futures [K, A, T, >=2] (the smallest summed distance to the
  others over the agents counted, agents_valid [A])."""
  xy = futures[..., :2]
  d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)                    # [K, K, A, T]
  return int(np.argmin((d * agents_valid[None, None, :, None]).sum((1, 2, 3))))


def plan_fn(draws, kind: str, num_samples: int, fcfg, weights, planner_cfg, settings,
            tolerance: float = 0.5):
  """A `closed_loop.simulate` plan_fn (observes_world) planning against the true draws:
  draws[i] the J draws (Scenes) of episode i; kind in KINDS; num_samples M (1 for 'one' and
  'oracle'); tolerance: `consistent_draws`'. Returns plans [B, T, 4]."""
  if kind not in KINDS:
    raise ValueError(f'true_closed_loop.plan_fn: kind must be one of {KINDS}, got {kind!r}')
  m = 1 if kind in ('one', 'oracle', 'medoid') else num_samples
  program = jax.jit(lambda batch, futures, ok: plan_against(
      batch, futures, weights, planner_cfg, settings, sample_valid=ok).states)

  def fn(batch, step, world):
    fut = np.zeros((len(world), m, fcfg.num_agents + 1, fcfg.future, 5), np.float32)
    ok = np.zeros((len(world), m), bool)
    ok[:, 0] = True                                        # finished episodes: a dummy problem
    agents_valid = np.asarray(batch.agents_valid[:, :, -1])
    for i, w in enumerate(world):
      if w is None:
        continue
      sim, t = w
      if kind == 'oracle':
        chosen = [sim]
      else:
        idx = consistent_draws(draws[i], sim, t, num_samples if kind != 'one' else 1,
                               tolerance)
        chosen = [draws[i][j] for j in idx]
      f = draw_futures(chosen, sim, t, fcfg)
      if kind == 'medoid':
        f = f[_medoid(f, agents_valid[i])][None]
      fut[i, :len(f)] = f
      ok[i, :len(f)] = True
    return program(jax.tree.map(jnp.asarray, batch), jnp.asarray(fut), jnp.asarray(ok))
  fn.observes_world = True
  return fn
