"""Hand-built planning problems shared by tests and benchmarks."""
import numpy as np


def straight_route(num_points=300, spacing=0.5, start=-20.0):
  """Route along +x: [R, 3] (x, y, heading=0)."""
  x = start + spacing * np.arange(num_points)
  return np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1).astype(np.float32)


def crossing_problem(num_samples=10, num_crossing=3, num_agents=4, speed=10.0, horizon=50,
                     dt=0.1, seed=0):
  """EV at 10 m/s on a straight road; agent 0 crosses the EV lane 30 m ahead in `num_crossing`
  of the samples (passing y=0 at t=3 s, when the EV would arrive) and stays off the road in the
  others. Other agents are padding (invalid, filled with NaN to check masking).

  Returns a dict of single-scene numpy arrays (plan() inputs without the batch axis).
  """
  rng = np.random.default_rng(seed)
  t = dt * np.arange(1, horizon + 1)
  agents = np.full((num_samples, num_agents, horizon, 3), np.nan, np.float32)
  for m in range(num_samples):
    if m < num_crossing:
      y = -6.0 + 2.0 * t          # crosses y=0 at t=3 s
      heading = np.pi / 2
    else:
      y = -6.0 + 0.0 * t - 0.2 * rng.random()   # waits at the kerb
      heading = np.pi / 2
    agents[m, 0, :, 0] = 30.0
    agents[m, 0, :, 1] = y
    agents[m, 0, :, 2] = heading
  valid = np.zeros((num_agents,), bool)
  valid[0] = True
  size = np.zeros((num_agents, 2), np.float32)
  size[0] = (1.0, 1.0)
  controls = np.zeros((horizon, 2), np.float32)
  return dict(ev_state=np.array([0.0, 0.0, 0.0, speed], np.float32),
              u0=controls, agents=agents, agents_size=size, agents_valid=valid,
              route=straight_route(), speed_limit=np.float32(speed),
              ev_size=np.array([4.5, 2.0], np.float32))


def batch(problem, b):
  """Stacks a single-scene problem dict b times along a new leading axis."""
  return {k: np.broadcast_to(np.asarray(v), (b,) + np.shape(v)).copy() for k, v in problem.items()}
