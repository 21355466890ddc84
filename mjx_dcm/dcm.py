"""Closed-form 3D DCM over linearly interpolated VRP waypoints (eqs. 1-3) and the DCM tracking
law (eqs. 4-5).

Conventions: the world frame has z up; b = sqrt(Delta z / g) (s); all positions are in metres.
The DCM is xi = x + b x_dot (eq. 1) and obeys xi_dot = (xi - v) / b (eq. 2), where v is the VRP.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class DcmPlan(NamedTuple):
  """A DCM plan over n VRP waypoints, with its boundary values precomputed.

  Attributes:
    vrp: (n, 3) VRP waypoints v_1..v_n.
    durations: (n - 1,) phase durations (s), all > 0.
    dcm: (n, 3) DCM at each waypoint's time, from the backward recursion; dcm[-1] = vrp[-1].
  """

  vrp: jax.Array
  durations: jax.Array
  dcm: jax.Array


def dcm_coefficients(duration: jax.Array, b: jax.Array, tau: jax.Array):
  """Coefficients of eq. (3) for a VRP moving linearly from v_0 to v_T.

  Within a phase of duration T, v(tau) = v_0 + (v_T - v_0) tau / T and eq. (2) with the terminal
  condition xi(T) has the solution xi(tau) = alpha v_0 + beta v_T + gamma xi(T) with

    gamma = exp((tau - T) / b),
    alpha = 1 - tau / T - b / T + (b / T) gamma,
    beta  = tau / T + b / T - (1 + b / T) gamma,

  so that alpha + beta + gamma = 1 and (alpha, beta, gamma)(T) = (0, 0, 1).

  Args:
    duration: T (s), > 0; any shape broadcastable with `tau`.
    b: DCM time constant (s), > 0.
    tau: time since the phase start (s), in [0, T].

  Returns:
    (alpha, beta, gamma), each with the broadcast shape of `duration` and `tau`.
  """
  r = b / duration
  gamma = jnp.exp((tau - duration) / b)
  alpha = 1.0 - tau / duration - r + r * gamma
  beta = tau / duration + r - (1.0 + r) * gamma
  return alpha, beta, gamma


def dcm_boundary_values(vrp_waypoints: jax.Array, durations: jax.Array, b: jax.Array) -> jax.Array:
  """DCM at every waypoint time, from the backward recursion with xi_end = v_n.

  Phase i runs from waypoint i to i + 1. Evaluating eq. (3) at tau = 0 gives
  xi_i = a_i + exp(-T_i / b) xi_{i+1} with a_i = alpha_i(0) v_i + beta_i(0) v_{i+1}, so by
  continuity at every phase boundary, xi_i = sum_{j >= i} exp(-(S_j - S_i) / b) a_j with the
  phase start times S and a_{n-1} = v_n. The sum is evaluated in parallel (no scan) with
  elementwise products, which keeps full float32 precision on accelerators.

  Args:
    vrp_waypoints: (n, 3) VRP waypoints, n >= 2.
    durations: (n - 1,) phase durations (s), all > 0 (not checked under `jit`).
    b: DCM time constant (s).

  Returns:
    (n, 3) DCM at the start of each phase; the last row is the terminal DCM v_n.
  """
  alpha0, beta0, _ = dcm_coefficients(durations, b, jnp.zeros_like(durations))
  a = alpha0[:, None] * vrp_waypoints[:-1] + beta0[:, None] * vrp_waypoints[1:]
  a = jnp.concatenate([a, vrp_waypoints[-1:]], axis=0)  # (n, 3)
  starts = jnp.concatenate([jnp.zeros((1,), durations.dtype), jnp.cumsum(durations)])  # (n,)
  lag = starts[None, :] - starts[:, None]  # S_j - S_i
  upper = lag >= 0.0
  weights = jnp.where(upper, jnp.exp(-jnp.where(upper, lag, 0.0) / b), 0.0)  # (n, n)
  return jnp.sum(weights[:, :, None] * a[None, :, :], axis=1)


def make_plan(vrp_waypoints: jax.Array, durations: jax.Array, b: jax.Array) -> DcmPlan:
  """Precomputes the boundary DCMs of a plan (see `dcm_boundary_values`)."""
  return DcmPlan(vrp_waypoints, durations, dcm_boundary_values(vrp_waypoints, durations, b))


def evaluate_plan(plan: DcmPlan, b: jax.Array, t: jax.Array):
  """DCM, its rate and the VRP of a precomputed plan at time t (eq. 3).

  Args:
    plan: a `DcmPlan` with n waypoints.
    b: DCM time constant (s).
    t: scalar time since the first waypoint (s); clipped to [0, sum(durations)]: before the plan
      the DCM is the first boundary value, after it the terminal DCM (at rest on the last VRP).

  Returns:
    xi: (3,) DCM.
    xi_dot: (3,) DCM velocity, (xi - v) / b (eq. 2).
    vrp: (3,) VRP, linear between the phase's two waypoints.
  """
  durations = plan.durations
  n = plan.vrp.shape[0]
  ends = jnp.cumsum(durations)  # (n - 1,)
  t = jnp.clip(t, 0.0, ends[-1])
  # Phase index: number of interior boundaries already passed. At a boundary the later phase
  # is used with tau = 0, where eq. (3) gives the shared boundary value.
  k = jnp.clip(jnp.sum(t >= ends[:-1]), 0, n - 2)
  start = jnp.where(k > 0, ends[jnp.maximum(k - 1, 0)], 0.0)
  duration = durations[k]
  tau = jnp.clip(t - start, 0.0, duration)
  alpha, beta, gamma = dcm_coefficients(duration, b, tau)
  v0, v1, xi1 = plan.vrp[k], plan.vrp[k + 1], plan.dcm[k + 1]
  xi = alpha * v0 + beta * v1 + gamma * xi1
  vrp = v0 + (v1 - v0) * (tau / duration)
  xi_dot = (xi - vrp) / b
  return xi, xi_dot, vrp


def dcm_at(vrp_waypoints: jax.Array, durations: jax.Array, b, t):
  """The DCM over explicit VRP waypoints, in closed form (eqs. 2-3).

  The VRP moves linearly from waypoint i to i + 1 during phase i; the DCM is the solution of
  xi_dot = (xi - v) / b that ends at rest on the last waypoint (xi(sum T) = v_n) and is continuous
  at every phase boundary.

  Args:
    vrp_waypoints: (n, 3) VRP waypoints (m), n >= 2.
    durations: (n - 1,) phase durations (s), all > 0 (not checked under `jit`).
    b: DCM time constant sqrt(Delta z / g) (s), scalar.
    t: scalar time since the first waypoint (s), clipped to [0, sum(durations)].

  Returns:
    xi: (3,) DCM (m).
    xi_dot: (3,) DCM velocity (m/s).
    vrp: (3,) VRP (m).
  """
  vrp_waypoints = jnp.asarray(vrp_waypoints)
  dtype = jnp.result_type(vrp_waypoints.dtype, float)
  vrp_waypoints = vrp_waypoints.astype(dtype)
  durations = jnp.asarray(durations, dtype)
  b = jnp.asarray(b, dtype)
  plan = make_plan(vrp_waypoints, durations, b)
  return evaluate_plan(plan, b, jnp.asarray(t, dtype))


def dcm_control(ref, xi: jax.Array, com: jax.Array, cfg, mass=None):
  """DCM tracking law (eq. 4) and the CoM force it asks for (eq. 5).

    v = v_ref + (I + b K_xi)(xi - xi_ref),      F = m / b^2 (x - v).

  F is the desired net force on the CoM (gravity included, F = m x_ddot_des), so the contact
  forces must add up to F - m g_vec = F + m g e_z.

  Args:
    ref: planner references (any object with `.dcm` and `.vrp`, each (..., 3)).
    xi: (..., 3) measured DCM, x + b x_dot (eq. 1).
    com: (..., 3) measured CoM position x.
    cfg: a `PlannerConfig` (b and K_xi).
    mass: robot mass (kg), scalar or (...,) traced array (e.g. randomized); default `cfg.mass`.

  Returns:
    v_cmd: (..., 3) commanded VRP (m).
    F_com: (..., 3) commanded net CoM force (N).
  """
  b = cfg.b
  xi, com = jnp.asarray(xi), jnp.asarray(com)
  k_xi = jnp.asarray(cfg.k_xi, jnp.result_type(xi.dtype, float))
  v_cmd = ref.vrp + (1.0 + b * k_xi) * (xi - ref.dcm)
  m = cfg.mass if mass is None else jnp.asarray(mass)[..., None]
  f_com = m / b**2 * (com - v_cmd)
  return v_cmd, f_com


def com_update(com: jax.Array, xi_start: jax.Array, xi_end: jax.Array, h: jax.Array, b):
  """Advances the CoM of x_dot = -(x - xi) / b (eq. 1) over h seconds, exactly for a DCM that
  moves linearly from `xi_start` to `xi_end` (a first-order hold).

  Args:
    com: (3,) CoM at the start (m).
    xi_start, xi_end: (3,) DCM at the start and at the end of the interval (m).
    h: interval (s), >= 0.
    b: DCM time constant (s).

  Returns:
    (3,) CoM at the end of the interval.
  """
  x = h / b
  decay = jnp.exp(-x)
  # Weight of the DCM's slope: 1 - (1 - e^-x) / x, with its series near x = 0.
  safe = jnp.where(x > 1e-4, x, 1.0)
  ramp = jnp.where(x > 1e-4, 1.0 - (1.0 - decay) / safe, 0.5 * x - x * x / 6.0)
  return decay * com + (1.0 - decay) * xi_start + ramp * (xi_end - xi_start)
