"""Batch: the fixed-shape pytree every model and planner reads (DESIGN.md section 3).

All arrays share the leading [B]; one `Sample` is the same dataclass without it (numpy).
EV frame at the current step: x forward, y left, metres, radians, m/s. A = N + 1 agents with the
EV at index 0; H history steps ending with the current one; T future steps; L lane-graph nodes of
P points; C crosswalks of Pc points; R route points.
"""
import flax.struct
import jax.numpy as jnp
import numpy as np

AGENT_FEATURES = ('x', 'y', 'heading', 'vx', 'vy')
LANE_FEATURES = ('x', 'y', 'heading', 'speed_limit', 'lane_type')
LOCAL_LANE_FEATURES = ('x', 'y', 'heading', 'speed_limit')


@flax.struct.dataclass
class Batch:
  agents: jnp.ndarray          # [B, A, H, 5] history (x, y, heading, vx, vy)
  agents_valid: jnp.ndarray    # [B, A, H] bool
  agents_type: jnp.ndarray     # [B, A] int (1 vehicle, 2 pedestrian, 3 cyclist, 0 padding/other)
  agents_size: jnp.ndarray     # [B, A, 2] (length, width)
  future: jnp.ndarray          # [B, A, T, 5] ground truth
  future_valid: jnp.ndarray    # [B, A, T] bool
  lanes: jnp.ndarray           # [B, L, P, 5] (x, y, heading, speed_limit, lane_type)
  lanes_valid: jnp.ndarray     # [B, L] bool
  lane_edges: jnp.ndarray      # [B, L, L] int (0 none, 1 succ, 2 pred, 3 left, 4 right, 5 conflict)
  crosswalks: jnp.ndarray      # [B, C, Pc, 2]
  crosswalks_valid: jnp.ndarray  # [B, C] bool
  route: jnp.ndarray           # [B, R, 3] (x, y, heading) reference line
  speed_limit: jnp.ndarray     # [B] m/s
  local_lanes: jnp.ndarray     # [B, A, 6, 100, 4] per-agent local lanes (vectorized-map ablation)
  local_lanes_valid: jnp.ndarray  # [B, A, 6] bool

  @property
  def batch_size(self) -> int:
    return self.agents.shape[0]


FIELDS = tuple(Batch.__dataclass_fields__)


def collate(samples, as_jax: bool = True) -> Batch:
  """Stacks single-sample Batches (numpy, no leading dim) into one Batch [B, ...]."""
  if not samples:
    raise ValueError('collate: no samples')
  stacked = {f: np.stack([getattr(s, f) for s in samples]) for f in FIELDS}
  if as_jax:
    stacked = {k: jnp.asarray(v.astype(np.float32) if v.dtype == np.float64 else v)
               for k, v in stacked.items()}
  return Batch(**stacked)
