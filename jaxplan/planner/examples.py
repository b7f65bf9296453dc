"""Hand-made planning problems (numpy, single scene) for tests, benchmarks and the REPL."""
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
      y = -6.0 + (2.0 + 0.05 * m) * t   # crosses y=0 near t=3 s; distinct per sample (no ties)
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


def curved_route(num_points=300, spacing=0.5, radius=40.0, start=-20.0):
  """Straight for 20 m, then a left arc of `radius`: [R, 3]."""
  s = start + spacing * np.arange(num_points)
  x = np.where(s < 0, s, radius * np.sin(np.maximum(s, 0) / radius))
  y = np.where(s < 0, 0.0, radius * (1 - np.cos(np.maximum(s, 0) / radius)))
  h = np.where(s < 0, 0.0, np.maximum(s, 0) / radius)
  return np.stack([x, y, h], -1).astype(np.float32)


def random_problem(rng, num_samples=10, num_agents=5, horizon=50, dtype=np.float32):
  """A random single-scene problem on a curved route with agents around the EV's corridor."""
  route = curved_route()
  agents = np.zeros((num_samples, num_agents, horizon, 3))
  for n in range(num_agents):
    base_s = rng.uniform(5, 60)
    speed = rng.uniform(0, 8)
    for m in range(num_samples):
      s = base_s + speed * 0.1 * np.arange(1, horizon + 1) * rng.uniform(0.5, 1.5)
      idx = np.clip((s + 20) / 0.5, 0, len(route) - 1).astype(int)
      lat = rng.normal(0, 1.5)
      nrm = np.stack([-np.sin(route[idx, 2]), np.cos(route[idx, 2])], -1)
      agents[m, n, :, :2] = route[idx, :2] + lat * nrm
      agents[m, n, :, 2] = route[idx, 2]
  valid = rng.random(num_agents) < 0.8
  valid[0] = True
  return dict(ev_state=np.array([0.0, 0.0, 0.0, rng.uniform(3, 12)], dtype),
              u0=(rng.normal(size=(horizon, 2)) * [1.0, 0.05]).astype(dtype),
              agents=agents.astype(dtype),
              agents_size=np.c_[rng.uniform(3, 6, num_agents), rng.uniform(1.5, 2.5, num_agents)].astype(dtype),
              agents_valid=valid, route=route.astype(dtype), speed_limit=dtype(rng.uniform(8, 15)),
              ev_size=np.array([4.8, 2.0], dtype))

