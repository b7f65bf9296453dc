"""Closed-loop simulation (the paper's Table IV): every 0.1 s the model re-observes the scene from
the simulated EV, re-plans, and the EV executes the first step of the plan (the first state of the
planner's bicycle-model rollout). Surrounding agents replay the log (non-reactive, as the paper)
or, with `agents='idm'`, follow their logged paths and brake for the EV (`jaxplan.eval.reactive`).
An episode stops at the first collision (oriented boxes against every valid logged agent),
off-route (EV centre more than 5 m from the route), or at the horizon / end of the log.

Why a jitted step inside a Python loop rather than one `lax.scan`: re-observation builds the
features (nearest agents, lane-graph nodes, crosswalks, route crop, local lanes) with the same
numpy code as the dataset, so closed-loop inputs are exactly the training inputs; all scenarios
advance together, so each simulated step is one jitted batched call of the model and planner,
which is where the time goes.

    results = simulate(plan_fn, scenes, fcfg, ClosedLoopConfig())
    plan_fn(batch, step) -> [B, T, >=3] EV-frame plan (numpy or jax) at simulation step `step`
    (0, 1, ...); `model_plan_fn` makes one that draws fresh samples at every step. A plan_fn may
    also return (plan, predictions [B, M, A, T, >=2]); with `record=n` the first n episodes then
    keep every step's plan, samples and agents in the world frame (`frames`, for
    `figures.episode_gif`). A plan_fn with the attribute `observes_world = True` is called as
    plan_fn(batch, step, world) instead, world[i] = (the simulated scene, its current step)
    for a running episode i, None for a finished one (e.g. `true_closed_loop.plan_fn`, which
    reads the true draws of the future of the agents in the batch).
"""
import dataclasses
import json

import jax
import numpy as np
from tqdm import tqdm

from jaxplan.batch import collate
from jaxplan.data.features import Frame, make_sample, prepare
from jaxplan.geometry import box_corners, boxes_overlap
from jaxplan.eval import metrics as M
from jaxplan.eval.baselines import jitted_method
from jaxplan.eval.reactive import IDMConfig, init_agents, step_agents
from jaxplan.scene import HEADING, LENGTH, TYPE, VALID, VX, VY, WIDTH, X, Y, wrap_angle

L2_STEPS = {'3s': 29, '5s': 49, '10s': 99}


AGENT_MODELS = ('log', 'idm')


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
  horizon: float = 15.0          # s simulated at most (or until the log ends)
  off_route: float = 5.0         # m from the route
  local_map: bool = False        # build per-agent local lanes (vectorized-map encoder only)
  agents: str = 'log'            # 'log': replay; 'idm': reactive (jaxplan.eval.reactive)
  idm: IDMConfig = IDMConfig()
  brake_decel: float = 5.0       # m/s^2 of the "could braking have avoided it" test (planner's)

  def __post_init__(self):
    if self.agents not in AGENT_MODELS:
      raise ValueError(f'ClosedLoopConfig.agents: must be one of {AGENT_MODELS}, '
                       f'got {self.agents!r}')


def _route_distance(xy, line):
  a, b = line[:-1, :2], line[1:, :2]
  ab = b - a
  t = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
  return float(np.min(np.linalg.norm(a + t[:, None] * ab - xy, axis=-1)))


def _collides(tracks, ev, t):
  """(EV (row ev) at step t overlaps any other valid agent at step t, one of those agents'
  centres is ahead of the EV's centre along its heading: the EV drove into it, the [N] mask of
  the agents tested)."""
  ok = tracks[:, t, VALID] > 0.5
  ok[ev] = False
  if not ok.any():
    return False, False, ok
  r = tracks[ok, t]
  e = tracks[ev, t]
  eb = box_corners(e[X], e[Y], e[HEADING], e[LENGTH], e[WIDTH])
  ob = box_corners(r[:, X], r[:, Y], r[:, HEADING], r[:, LENGTH], r[:, WIDTH])
  hit = boxes_overlap(eb[None], ob)
  ahead = (r[:, X] - e[X]) * np.cos(e[HEADING]) + (r[:, Y] - e[Y]) * np.sin(e[HEADING]) > 0
  return bool(np.any(hit)), bool(np.any(hit & ahead)), ok


def _frame_record(sim, t, frame, plan, predictions):
  """One recorded step in the world frame: the plan [T, 2], the samples [M, A, T, 2] (or None),
  the agents' rows of the simulated tracks at step t [N, 7] (x, y, heading, length, width,
  valid, type)."""
  rec = {'step': t, 'plan': frame.to_world(plan[:, :2]),
         'agents': sim.tracks[:, t, [X, Y, HEADING, LENGTH, WIDTH, VALID, TYPE]].copy()}
  if predictions is not None:
    p = predictions[..., :2]
    rec['samples'] = frame.to_world(p.reshape(-1, 2)).reshape(p.shape)
  return rec


def simulate(plan_fn, scenes, fcfg, cfg: ClosedLoopConfig = ClosedLoopConfig(),
             progress: bool = False, record: int = 0):
  """Runs every scene in closed loop; returns a list of per-scenario dicts (metrics and the
  simulated / logged EV trajectories; for the first `record` scenes also 'frames', one record per
  simulated step: see `_frame_record`)."""
  preps = [prepare(s, fcfg) for s in scenes]
  sims = [dataclasses.replace(s, tracks=s.tracks.copy()) for s in scenes]
  t0s = [s.current_index for s in scenes]
  ends = [min(s.num_steps - 1, t0 + int(round(cfg.horizon / s.dt))) for s, t0 in zip(scenes, t0s)]
  status = ['running'] * len(scenes)
  ahead = [False] * len(scenes)
  stop_step = list(t0s)
  steps = max(e - t0 for e, t0 in zip(ends, t0s))
  last = [None] * len(scenes)
  reactive = [init_agents(s, t0, cfg.idm) if cfg.agents == 'idm' else []
              for s, t0 in zip(scenes, t0s)]
  frames = [[] for _ in range(min(record, len(scenes)))]
  # per scene, the agents the EV was tested against at some simulated step (every valid one)
  checked = [np.zeros(s.tracks.shape[0], bool) for s in scenes]
  for k in tqdm(range(steps), desc='closed loop', disable=not progress):
    active = [i for i, st in enumerate(status) if st == 'running']
    if not active:
      break
    samples = []
    for i, sim in enumerate(sims):
      if status[i] == 'running':
        last[i] = make_sample(sim, t0s[i] + k, fcfg, preps[i], local_map=cfg.local_map,
                              partial_future=True)
      samples.append(last[i])
    if getattr(plan_fn, 'observes_world', False):
      world = [(sims[i], t0s[i] + k) if status[i] == 'running' else None
               for i in range(len(sims))]
      out = jax.device_get(plan_fn(collate(samples), k, world))
    else:
      out = jax.device_get(plan_fn(collate(samples), k))
    plan, preds = (out if isinstance(out, tuple) else (out, None))
    plan = np.asarray(plan)
    for i in active:
      sim, t = sims[i], t0s[i] + k
      ev = sim.sdc_index
      row = sim.tracks[ev, t]
      frame = Frame(row[X], row[Y], row[HEADING])
      if i < len(frames):
        frames[i].append(_frame_record(sim, t, frame, plan[i],
                                       None if preds is None else np.asarray(preds[i])))
      p = plan[i, 0]
      xy = frame.to_world(p[None, :2])[0]
      heading = wrap_angle(row[HEADING] + p[2])
      if plan.shape[-1] == 4:                    # planner states (x, y, heading, speed)
        speed = float(p[3])
      elif plan.shape[-1] >= 5:                  # predicted states (x, y, heading, vx, vy)
        speed = float(np.hypot(p[3], p[4]))
      else:
        speed = float(np.linalg.norm(xy - row[[X, Y]]) / sim.dt)
      nxt = sim.tracks[ev, t + 1]
      nxt[[X, Y]] = xy
      nxt[HEADING] = heading
      nxt[VX], nxt[VY] = speed * np.cos(heading), speed * np.sin(heading)
      nxt[LENGTH], nxt[WIDTH] = row[LENGTH], row[WIDTH]
      nxt[VALID] = 1.0
      stop_step[i] = t + 1
      step_agents(reactive[i], sim.tracks, t, ev, sim.dt, cfg.idm)
      hit, ahead[i], tested = _collides(sim.tracks, ev, t + 1)
      checked[i] |= tested
      if hit:
        status[i] = 'collision'
      elif _route_distance(xy, preps[i].route_line) > cfg.off_route:
        status[i] = 'off_route'
      elif t + 1 >= ends[i]:
        status[i] = 'horizon'
  eps = [_episode(scenes[i], sims[i], t0s[i], stop_step[i], status[i], ahead[i],
                  cfg.brake_decel, ends[i]) for i in range(len(scenes))]
  for ep, fr in zip(eps, frames):
    ep['frames'] = fr
  for ep, c in zip(eps, checked):
    ep['checked_agents'] = int(c.sum())
  return eps


def save_episodes(path: str, episodes):
  """Writes the episodes' metrics to a JSON list (the trajectories and frames left out)."""
  with open(path, 'w') as f:
    json.dump([{k: v for k, v in e.items() if k not in ('traj', 'log', 'frames')}
               for e in episodes], f, indent=1)


def braking_drives_into(sim, t0, stop, brake_decel):
  """Would the EV, braking at brake_decel from its state at t0 along its heading until it
  stands, drive into one of the agents as they moved in the episode (and as logged after its
  last step `stop`)? Then a drove-into collision of the episode was lost at its start (open
  loop's `drove_into_avoidable` test). Reactive agents are taken as they reacted to the EV that
  was simulated."""
  ev, e = sim.sdc_index, sim.tracks[sim.sdc_index, t0]
  speed = float(np.hypot(e[VX], e[VY]))
  # until the braking EV stands (past the episode's end if need be, against the log there)
  n = min(sim.tracks.shape[1] - 1 - t0,
          max(stop - t0, int(np.ceil(speed / brake_decel / sim.dt)) + 1))
  if n <= 0:
    return False
  state = np.array([[e[X], e[Y], e[HEADING], speed]], np.float32)
  brake = M.braking_plan(state, n, sim.dt, brake_decel)                     # [1, n, 3]
  others = np.delete(np.arange(sim.tracks.shape[0]), ev)
  fut = sim.tracks[others, t0 + 1:t0 + n + 1]                               # [N, n, 10]
  into = M.collision_ahead(brake, e[None, [LENGTH, WIDTH]].astype(np.float32),
                           fut[None, ..., [X, Y, HEADING]].astype(np.float32),
                           sim.tracks[None, others][..., [LENGTH, WIDTH]].max(2).astype(np.float32),
                           fut[None, ..., VALID] > 0.5)
  return bool(np.asarray(into)[0])


def _episode(log, sim, t0, stop, status, ahead=False, brake_decel=5.0, end=None):
  """Metrics of one simulated episode from step t0 to `stop`; `end` is the last step the
  simulation could have reached (the horizon or the log's end; default `stop`)."""
  end = stop if end is None else end
  ev = log.sdc_index
  traj = sim.tracks[ev, t0:stop + 1][:, [X, Y, HEADING]]                # includes the start
  logged = log.tracks[ev, t0:stop + 1]
  log_ok = logged[:, VALID] > 0.5
  steps = np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=-1)
  out = {'scenario': log.scenario_id, 'status': status,
         'success': float(status not in ('collision', 'off_route')),
         'collision': float(status == 'collision'),
         'collision_ahead': float(status == 'collision' and ahead),
         'collision_ahead_avoidable': float(status == 'collision' and ahead
                                            and not braking_drives_into(sim, t0, stop,
                                                                        brake_decel)),
         'off_route': float(status == 'off_route'),
         'steps': stop - t0, 'progress': float(steps.sum())}
  vmin, has = M.min_speed(traj[None].astype(np.float32), np.ones((1, len(traj)), bool), log.dt)
  out['min_speed'] = float(vmin[0]) if bool(has[0]) else float('nan')
  out['reversing'] = float(out['min_speed'] < M.REVERSING_SPEED) if bool(has[0]) else float('nan')
  dyn = M.dynamics(traj[None, 1:].astype(np.float32), np.ones((1, stop - t0), bool), log.dt)
  hum = M.dynamics(logged[None, 1:, :3].astype(np.float32), log_ok[None, 1:], log.dt)
  for k in ('acc', 'jerk', 'lat_acc', 'lat_acc_curv'):
    out[k] = float(dyn[k][0][0]) if bool(dyn[k][1][0]) else float('nan')
    out['human_' + k] = float(hum[k][0][0]) if bool(hum[k][1][0]) else float('nan')
  # L2 to the log at 3 / 5 / 10 s after the start; an episode stopped early (collision,
  # off-route) is padded with its last point (DIPP); NaN beyond what the simulation could reach
  # (a 5 s horizon has no L2@10s) and where the log itself has no valid state there.
  for name, idx in L2_STEPS.items():
    j = idx + 1
    p = traj[min(j, len(traj) - 1), :2]
    tl = t0 + j
    if tl <= end and tl < log.num_steps and log.tracks[ev, tl, VALID] > 0.5:
      out['l2_' + name] = float(np.linalg.norm(p - log.tracks[ev, tl, [X, Y]]))
    else:
      out['l2_' + name] = float('nan')
  out['traj'] = traj
  out['log'] = np.where(log_ok[:, None], logged[:, [X, Y, HEADING]], np.nan)
  return out


TABLE4 = (('Success %', 'success', 100.0), ('Collision %', 'collision', 100.0),
          ('Drove into %', 'collision_ahead', 100.0),
          ('Avoidable into %', 'collision_ahead_avoidable', 100.0),
          ('Off-route %', 'off_route', 100.0), ('Reversing %', 'reversing', 100.0),
          ('Progress m', 'progress', 1.0),
          ('Acc m/s²', 'acc', 1.0), ('Jerk m/s³', 'jerk', 1.0), ('Lat acc m/s²', 'lat_acc', 1.0),
          ('Lat acc v²κ m/s²', 'lat_acc_curv', 1.0), ('L2@3s m', 'l2_3s', 1.0), ('L2@5s m', 'l2_5s', 1.0), ('L2@10s m', 'l2_10s', 1.0))


def confidence(episodes) -> dict:
  """name -> (mean, 95% half-width, n) over episodes (NaNs skipped)."""
  out = {}
  for _, k, _ in TABLE4:
    v = np.array([e[k] for e in episodes], np.float64)
    v = v[np.isfinite(v)]
    n = v.size
    out[k] = (float(v.mean()) if n else float('nan'),
              1.96 * v.std(ddof=1) / np.sqrt(n) if n > 1 else float('nan'), n)
  return out


def model_plan_fn(model, params, method_fn, key, num_samples, ddim_steps,
                  with_predictions: bool = False):
  """A jitted plan_fn for `simulate`: (batch, step) -> EV plan [B, T, >=3] of a
  jaxplan.eval.baselines method, with the key fold_in(key, step): every re-plan draws fresh
  samples (one fixed key would re-use the same noise at every step), and a run is repeatable.
  with_predictions: return (plan, the method's predictions [B, M, A, T, >=2]) instead (for
  `simulate(..., record=n)`; methods without predictions give None)."""
  import jax.numpy as jnp
  f = jitted_method(model, method_fn, num_samples, ddim_steps)

  def plan_fn(batch, step):
    o = f(params, jax.tree.map(jnp.asarray, batch), jax.random.fold_in(key, step))
    return (o.plan, o.predictions) if with_predictions else o.plan
  return plan_fn
