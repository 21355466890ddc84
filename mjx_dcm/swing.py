"""Swing-foot trajectories: sixth-order polynomials from lift-off to touchdown."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _blend(s):
  """Quintic q(s) = 10 s^3 - 15 s^4 + 6 s^5 and its first two derivatives in s.

  q(0) = 0, q(1) = 1, q(1/2) = 1/2, q' = q'' = 0 at both ends.
  """
  q = s**3 * (10.0 + s * (-15.0 + 6.0 * s))
  dq = s**2 * (30.0 + s * (-60.0 + 30.0 * s))
  ddq = s * (60.0 + s * (-180.0 + 120.0 * s))
  return q, dq, ddq


def _bump(s):
  """Sixth-order bump r(s) = 64 s^3 (1 - s)^3 and its first two derivatives in s.

  r(0) = r(1) = 0, r(1/2) = 1, r' = r'' = 0 at both ends.
  """
  r = 64.0 * s**3 * (1.0 + s * (-3.0 + s * (3.0 - s)))
  dr = 64.0 * s**2 * (3.0 + s * (-12.0 + s * (15.0 - 6.0 * s)))
  ddr = 64.0 * s * (6.0 + s * (-36.0 + s * (60.0 - 30.0 * s)))
  return r, dr, ddr


def sixth_order(p0: jax.Array, p1: jax.Array, p_mid: jax.Array, duration, tau):
  """The sixth-order polynomial through p0, p_mid and p1 with zero end rates.

  The 7 coefficients meet p(0) = p0, p(T) = p1, p(T/2) = p_mid and zero velocity and acceleration
  at both ends: p = p0 + (p1 - p0) q(s) + (p_mid - (p0 + p1) / 2) r(s), s = tau / T. With
  p_mid = (p0 + p1) / 2 it is the quintic minimum-jerk profile.

  Args:
    p0, p1, p_mid: (..., d) start, end and mid-time values.
    duration: T (s), > 0.
    tau: time since the start (s), clipped to [0, T].

  Returns:
    pos, vel, acc: (..., d) value and its first two time derivatives.
  """
  s = jnp.clip(tau / duration, 0.0, 1.0)
  q, dq, ddq = _blend(s)
  r, dr, ddr = _bump(s)
  delta = p1 - p0
  lift = p_mid - 0.5 * (p0 + p1)
  pos = p0 + delta * q + lift * r
  vel = (delta * dq + lift * dr) / duration
  acc = (delta * ddq + lift * ddr) / duration**2
  return pos, vel, acc


def wrap_angle(a: jax.Array) -> jax.Array:
  """Wraps angles to [-pi, pi)."""
  return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def swing_trajectory(start_pos: jax.Array, end_pos: jax.Array, start_yaw, end_yaw, apex_height,
                     duration, tau, end_vel=None, end_acc=None):
  """Swing-foot pose, velocity and acceleration from lift-off to touchdown.

  The position is a sixth-order polynomial (one per axis) with zero velocity and acceleration at
  lift-off and touchdown; at mid-swing x, y are halfway and z is `apex_height` above the line
  from lift-off to touchdown. The yaw is interpolated linearly between its end values along the
  same path parameter q(s) as x and y (so the yaw rate is zero at both ends); the difference is
  taken the short way round.

  The end point may move (a step adjustment): with its rate and acceleration given, the returned
  velocity and acceleration are the exact time derivatives of p0 + (p1(t) - p0) q(s) + lift r(s).

  Args:
    start_pos, end_pos: (3,) lift-off and touchdown positions (m).
    start_yaw, end_yaw: scalar yaw at lift-off and touchdown (rad).
    apex_height: apex above the lift-off/touchdown line at mid-swing (m).
    duration: swing (single-support) duration (s).
    tau: time since lift-off (s), clipped to [0, duration].
    end_vel, end_acc: optional (3,) rate (m/s) and acceleration (m/s^2) of `end_pos`.

  Returns:
    pos, vel, acc: (3,) foot position (m), velocity (m/s), acceleration (m/s^2).
    yaw, yaw_rate, yaw_acc: scalars (rad, rad/s, rad/s^2).
  """
  mid = 0.5 * (start_pos + end_pos) + jnp.array([0.0, 0.0, 1.0], start_pos.dtype) * apex_height
  pos, vel, acc = sixth_order(start_pos, end_pos, mid, duration, tau)
  s = jnp.clip(tau / duration, 0.0, 1.0)
  q, dq, ddq = _blend(s)
  if end_vel is not None:
    vel = vel + end_vel * q
    acc = acc + 2.0 * end_vel * dq / duration
  if end_acc is not None:
    acc = acc + end_acc * q
  dyaw = wrap_angle(end_yaw - start_yaw)
  yaw = start_yaw + dyaw * q
  yaw_rate = dyaw * dq / duration
  yaw_acc = dyaw * ddq / duration**2
  return pos, vel, acc, yaw, yaw_rate, yaw_acc
