"""Test fixtures: re-exports the planner's example problems, plus default weights."""
from jaxplan.planner.examples import batch, crossing_problem, curved_route, random_problem, straight_route  # noqa: F401


WEIGHTS = dict(speed=1.0, acc=1.0, jerk=1.0, steer=1.0, steer_rate=1.0, lane_xy=2.0,
               lane_heading=10.0, red_light=10.0, safety=10.0)
