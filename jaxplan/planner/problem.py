"""The planning problem: static settings (`PlannerConfig`) and per-scene arrays (`PlanContext`)."""
import dataclasses
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from jaxplan.planner.dynamics import BicycleParams
from jaxplan.planner.frenet import project


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """Static planner settings (hashable: pass as a jit static argument). See configs/default.py.

  The field defaults are the paper's planner (DIPP's constants, the Frenet-corridor safety
  term); configs/default.py, from which every training and evaluation config is built, picks
  the circle-clearance term (`safety='circles'`) instead."""
  dt: float = 0.1
  wheelbase: float = 3.089
  max_accel: float = 5.0
  max_steer: float = 0.5
  terms: tuple = ('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy', 'lane_heading',
                  'safety')
  lane_stride: int = 2
  key_times: tuple = (1, 3, 6, 10, 15, 20, 25, 30, 40, 50)
  cvar_delta: float = 0.1
  safety: str = 'frenet'         # gap model: 'frenet' (the paper's corridor) or 'circles'
  safety_margin: float = 5.0     # m added to the half lengths (frenet; circles: agents in path)
  lateral_margin: float = 0.5    # m added to the half widths for the corridor / in-path test
  safety_stride: int = 2         # circles: a row every safety_stride-th step
  circle_margin: float = 1.0     # circles: m of clearance beyond the circles' contact
  stop_margin: float = 3.0
  damping: float = 1e-4

  @property
  def bicycle(self) -> BicycleParams:
    return BicycleParams(self.dt, self.wheelbase, self.max_accel, self.max_steer)

  @classmethod
  def from_config(cls, cfg) -> 'PlannerConfig':
    """Builds from an ml_collections planner section; unknown or bad values raise ValueError."""
    from jaxplan.planner.costs import COST_TERMS  # local: costs imports this module
    fields = {f.name for f in dataclasses.fields(cls)}
    ignored = {'fixed_weights', 'default_weights', 'train', 'test'}
    values = {}
    for key in cfg.keys():
      if key in ignored:
        continue
      if key not in fields:
        raise ValueError(f'planner config: unknown key {key!r}; known: {sorted(fields | ignored)}')
      v = cfg[key]
      values[key] = tuple(v) if isinstance(v, (list, tuple)) else v
    out = cls(**values)
    for name in out.terms:
      if name not in COST_TERMS:
        raise ValueError(f'planner config: terms: unknown cost term {name!r}; '
                         f'known: {sorted(COST_TERMS)}')
    if out.safety not in ('frenet', 'circles'):
      raise ValueError(f"planner config: safety must be 'frenet' or 'circles', got {out.safety!r}")
    for key in ('dt', 'wheelbase', 'max_accel', 'max_steer', 'lane_stride', 'safety_stride'):
      if not getattr(out, key) > 0:
        raise ValueError(f'planner config: {key} must be > 0, got {getattr(out, key)}')
    if not 0 < out.cvar_delta <= 1:
      raise ValueError(f'planner config: cvar_delta must be in (0, 1], got {out.cvar_delta}')
    if out.damping < 0:
      raise ValueError(f'planner config: damping must be >= 0, got {out.damping}')
    return out


@flax.struct.dataclass
class PlanContext:
  """Everything one scene's cost depends on besides the controls (EV frame, metres, radians).

  Single scene; `jax.vmap` adds a leading [B]. M samples, N agents, T steps, K key times, R route
  points.
  """
  ev_state: jax.Array      # [4] current EV state (x, y, heading, v)
  ev_size: jax.Array       # [2] EV (length, width)
  route: jax.Array         # [R, 3] reference line (x, y, heading)
  speed_limit: jax.Array   # [] m/s
  agents: jax.Array        # [M, N, T, 3] predicted SA (x, y, heading), masked entries zeroed
  agents_size: jax.Array   # [N, 2] (length, width)
  agents_valid: jax.Array  # [N] bool
  sample_valid: jax.Array  # [M] bool
  stop_s: jax.Array        # [] arc length of a red-light stop line on the route, inf if none
  # Derived once per scene by `make_context` (no gradient needed: used to pick the lead agent):
  agents_s: jax.Array      # [M, N, K] Frenet s of each agent at the key times
  agents_l: jax.Array      # [M, N, K] Frenet l at the key times


def make_context(ev_state, ev_size, route, speed_limit, agents, agents_size, agents_valid,
                 cfg: PlannerConfig, sample_valid: Optional[jax.Array] = None,
                 stop_s: Optional[jax.Array] = None) -> PlanContext:
  """Builds a single-scene `PlanContext`, zeroing masked agents (NaNs there never propagate).

  Shapes as in `PlanContext`; agents [M, N, T, 3]. vmap this for a batch.
  """
  m, n = agents.shape[:2]
  agents_valid = jnp.asarray(agents_valid, bool)
  agents = jnp.where(agents_valid[None, :, None, None], agents, 0.0)
  agents = jnp.where(jnp.isfinite(agents), agents, 0.0)
  agents_size = jnp.where(agents_valid[:, None], agents_size, 0.0)
  sample_valid = jnp.ones((m,), bool) if sample_valid is None else jnp.asarray(sample_valid, bool)
  stop_s = jnp.asarray(jnp.inf if stop_s is None else stop_s, agents.dtype)
  key_idx = jnp.asarray(cfg.key_times) - 1
  route = jnp.asarray(route, agents.dtype)
  proj = project(jax.lax.stop_gradient(agents[:, :, key_idx, :2]), route)
  return PlanContext(
      ev_state=jnp.asarray(ev_state, agents.dtype), ev_size=jnp.asarray(ev_size, agents.dtype),
      route=route, speed_limit=jnp.asarray(speed_limit, agents.dtype), agents=agents,
      agents_size=agents_size, agents_valid=agents_valid, sample_valid=sample_valid,
      stop_s=stop_s, agents_s=proj.s, agents_l=proj.l)
