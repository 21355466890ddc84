"""The DCM/VRP walking planner in JAX: velocity commands to DCM, CoM and foot references.

    >>> import jax, jax.numpy as jnp, robots, mjx_dcm
    >>> cfg = mjx_dcm.PlannerConfig.from_robot(robots.load("h1_2"))
    >>> planner = mjx_dcm.make_planner(cfg)
    >>> feet, yaws = mjx_dcm.standing_feet(robots.load("h1_2"))
    >>> state = planner.init(feet, yaws)
    >>> state, refs = jax.jit(planner.step)(state, jnp.array([0.2, 0., 0.]), 0.005)
    >>> v_cmd, f_com = mjx_dcm.dcm_control(refs, xi_measured, com_measured, cfg)  # eqs. 4-5

`python -m mjx_dcm.plot --robot h1_2 --command 0.2,0,0.2 --seconds 6 --out plan.png` draws a plan.

Equations cite the paper's "DCM Trajectory Generation" section: eq. (1) the DCM, (2) its
dynamics, (3) the closed form per phase, (4) the DCM tracking law, (5) the CoM force.
"""

from mjx_dcm._config import PlannerConfig, PlannerConfigError
from mjx_dcm.dcm import (DcmPlan, com_update, dcm_at, dcm_boundary_values, dcm_coefficients,
                         dcm_control, evaluate_plan, make_plan)
from mjx_dcm.footsteps import LEFT, RIGHT, clip_command, plan_footsteps, step_displacement
from mjx_dcm.planner import (Planner, PlannerState, References, init, make_planner, rollout,
                             standing_feet, step, step_adjustment)
from mjx_dcm.swing import sixth_order, swing_trajectory, wrap_angle

__all__ = [
    "DcmPlan", "LEFT", "Planner", "PlannerConfig", "PlannerConfigError", "PlannerState", "RIGHT",
    "References", "clip_command", "com_update", "dcm_at", "dcm_boundary_values",
    "dcm_coefficients", "dcm_control", "evaluate_plan", "init", "make_plan", "make_planner",
    "plan_footsteps", "rollout", "sixth_order", "standing_feet", "step", "step_adjustment",
    "step_displacement", "swing_trajectory", "wrap_angle",
]
