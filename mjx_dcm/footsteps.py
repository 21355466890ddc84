"""Footsteps from velocity commands."""

from __future__ import annotations

import jax
import jax.numpy as jnp

LEFT, RIGHT = 0, 1  # Foot indices, in the order of `robots.SIDES`.


def clip_command(cfg, command: jax.Array):
  """Clips a velocity command to the configured limits.

  Args:
    cfg: a `PlannerConfig`.
    command: (3,) (vx, vy, wz) in the heading frame (m/s, m/s, rad/s).

  Returns:
    command: (3,) clipped command.
    clipped: scalar bool, True when any component was out of range (or not finite, in which case
      it is replaced by 0).
  """
  command = jnp.asarray(command)
  command = command.astype(jnp.result_type(command.dtype, float))
  vx_max, vy_max, wz_max = cfg.max_command
  lo = jnp.array([cfg.min_vx, -vy_max, -wz_max], command.dtype)
  hi = jnp.array([vx_max, vy_max, wz_max], command.dtype)
  finite = jnp.isfinite(command)
  clean = jnp.where(finite, command, 0.0)
  out = jnp.clip(clean, lo, hi)
  clipped = jnp.any(out != command) | jnp.any(~finite)
  return out, clipped


def step_displacement(command: jax.Array, step_duration) -> jax.Array:
  """Displacement of the heading frame over one step at a constant command, in the frame at the
  start of the step: the exact integral of R(wz t) (vx, vy) over [0, T].

  Args:
    command: (3,) (vx, vy, wz).
    step_duration: T (s).

  Returns:
    (2,) displacement (m).
  """
  vx, vy, wz = command[0], command[1], command[2]
  a = wz * step_duration
  small = jnp.abs(a) < 1e-4
  safe_a = jnp.where(small, 1.0, a)
  # sin(a)/a and (1 - cos a)/a with their series near 0.
  sinc = jnp.where(small, 1.0 - a * a / 6.0, jnp.sin(safe_a) / safe_a)
  cosc = jnp.where(small, 0.5 * a - a**3 / 24.0, (1.0 - jnp.cos(safe_a)) / safe_a)
  t = step_duration
  return jnp.stack([t * (sinc * vx - cosc * vy), t * (cosc * vx + sinc * vy)])


def plan_footsteps(cfg, stance_pos: jax.Array, stance_yaw, stance_side, command: jax.Array,
                   n: int):
  """The next n footsteps after a stance foot, for a constant command.

  A heading frame sits between the feet: at the stance foot, shifted by half the stance width
  towards the other side, with the stance foot's yaw. Each step it moves by the command
  integrated over one step duration (`step_displacement`) and turns by wz T. Footstep j sits half
  a stance width to its side of the heading frame after j steps and takes its yaw. Sides
  alternate, starting with the foot opposite `stance_side`.

  Sideways, the leading foot (the one on the side of vy) steps out by 2 vy T and the trailing
  foot closes to the nominal stance width, so the feet are never closer than `stance_width`
  while the mean lateral velocity is still vy. A zero command gives steps in place at the
  nominal stance width.

  Args:
    cfg: a `PlannerConfig`.
    stance_pos: (3,) stance foot position (m); its z is kept (flat floor).
    stance_yaw: scalar stance foot yaw (rad).
    stance_side: scalar int, `LEFT` (0) or `RIGHT` (1).
    command: (3,) clipped (vx, vy, wz).
    n: number of footsteps (static).

  Returns:
    pos: (n, 3) footstep positions (m).
    yaw: (n,) footstep yaws (rad), unwrapped.
  """
  dtype = stance_pos.dtype
  half_width = 0.5 * cfg.stance_width
  t_step = cfg.step_duration
  stance_sign = jnp.where(stance_side == LEFT, 1.0, -1.0).astype(dtype)  # +y for the left foot
  yaw0 = jnp.asarray(stance_yaw, dtype)
  lateral0 = jnp.stack([-jnp.sin(yaw0), jnp.cos(yaw0)])  # heading frame's +y axis, (2,)
  centre0 = stance_pos[:2] - stance_sign * half_width * lateral0

  j = jnp.arange(1, n + 1, dtype=dtype)  # steps ahead
  # Footstep j is on the stance side for even j, on the other side for odd j.
  signs = jnp.where(jnp.arange(1, n + 1) % 2 == 1, -stance_sign, stance_sign).astype(dtype)
  dyaw = command[2] * t_step
  yaws = yaw0 + j * dyaw  # (n,)
  leading = signs * command[1] > 0.0
  step_commands = jnp.stack([
      jnp.broadcast_to(command[0], (n,)), jnp.where(leading, 2.0 * command[1], 0.0),
      jnp.broadcast_to(command[2], (n,))], axis=-1)  # (n, 3)
  disp = jax.vmap(step_displacement, in_axes=(0, None))(step_commands, t_step)  # (n, 2)
  # The step from j-1 to j starts with yaw0 + (j-1) dyaw.
  c, s = jnp.cos(yaws - dyaw), jnp.sin(yaws - dyaw)
  step_vecs = jnp.stack([c * disp[:, 0] - s * disp[:, 1], s * disp[:, 0] + c * disp[:, 1]], -1)
  centres = centre0 + jnp.cumsum(step_vecs, axis=0)  # (n, 2)
  lateral = jnp.stack([-jnp.sin(yaws), jnp.cos(yaws)], -1)  # (n, 2)
  xy = centres + (signs * half_width)[:, None] * lateral
  z = jnp.broadcast_to(stance_pos[2], (n,))
  return jnp.concatenate([xy, z[:, None]], axis=-1), yaws
