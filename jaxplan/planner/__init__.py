"""The differentiable Gauss-Newton planner with empirical CVaR over sampled futures."""
from jaxplan.planner.costs import COST_TERMS, CostTerm, get_terms, register_cost_term
from jaxplan.planner.cvar import safety_gaps, top_k_mean, top_k_residuals
from jaxplan.planner.dynamics import BicycleParams, bound_controls, rollout, wrap_angle
from jaxplan.planner.frenet import Projection, project
from jaxplan.planner.gauss_newton import Solution, SolveStats, solve
from jaxplan.planner.plan import (PlanResult, check_plan_inputs, input_checks, make_residual_fn, plan,
                                  solve_scene)
from jaxplan.planner.problem import PlanContext, PlannerConfig, make_context
