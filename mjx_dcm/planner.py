"""The walking planner: velocity command -> footsteps -> VRP waypoints -> DCM, CoM and feet.

One `step` per control tick, for one robot; `jax.vmap` it over environments. The state is a
fixed-shape pytree, so neither the command values nor the gait phase ever change what is traced.

Gait. The planner is time-driven. A step cycle starts at a touchdown: a double support (DS)
moves the VRP linearly from the previous stance foot to the new one, then a single support (SS)
holds the VRP on the stance foot while the other foot swings to the next footstep. The cycle
ends at the scheduled touchdown time, or earlier when the swing foot reports contact after
`touchdown_min_progress` of its swing. At each touchdown the preview is replanned from the
current command, so a new command takes effect from the next footstep on.

Standing start. `init` puts the robot in double support with the DCM = CoM above the feet's
centre, at rest (VRP = DCM). The first DS, of `start_double_support_duration`, shifts the VRP to
the first stance foot. A zero command makes the robot step in place at the nominal stance width
(the gait never stops), which keeps starting and stopping on the same smooth path.

Step adjustment. Given the measured DCM, `step` closes the DCM loop through the footsteps: in
single support the swing target, and the preview after it, move by the DCM error projected to
touchdown (`step_adjustment`), which is what keeps a line foot, that cannot shift its CoP across
its line, balanced. Given the measured feet, a touchdown replans from where the feet actually are.
Either displacement of the footsteps is taken into the new plan at once, not blended out, so the
DCM plan after touchdown is the one the robot can follow from its measured DCM.

Continuity. Each plan's DCM is exact and continuous within itself (eq. 3 with the backward
recursion), but a new plan generally starts from a different DCM than the old one reached. The
mismatch (DCM and VRP) is carried by a cubic blend that starts at the old plan's DCM and VRP and
fades to the new plan over `blend_duration`; the blend pair still satisfies eq. (2), so the
references stay consistent: dcm_dot = (dcm - vrp) / b at every tick, and dcm, vrp are continuous
at replans.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mjx_dcm import dcm as dcm_lib
from mjx_dcm.footsteps import LEFT, RIGHT, clip_command, plan_footsteps
from mjx_dcm.swing import swing_trajectory, wrap_angle


class PlannerState(NamedTuple):
  """Planner state of one robot (N = `n_preview_steps`, n = 2 N + 3 waypoints).

  Attributes:
    time: () time of the last `step` (s).
    cycle_start: () start of the current step cycle, the last touchdown (s).
    ds_duration: () duration of the current cycle's double support (s).
    stance_side: () int32, the foot that carries the single support of this cycle (0 left).
    footstep_pos: (N + 2, 3) the swing foot's lift-off, the stance foot, then N footsteps ahead;
      row 2 is the current swing target (m).
    footstep_yaw: (N + 2,) their yaws (rad).
    plan: `DcmPlan` of this cycle; its times start at the cycle's scheduled start, which is later
      than `cycle_start` after an early touchdown (see `_plan_start`).
    blend_start: () start of the replan blend (s).
    blend_offset: (3,) DCM offset of the blend at its start (m).
    blend_rate: (3,) rate of that offset at its start (m/s).
    com: (3,) CoM reference at `time` (m).
    dcm: (3,) DCM reference at `time` (m).
    command: (3,) clipped command of the last replan.
    n_steps: () int32, touchdowns so far.
    step_offset: (3,) step adjustment of the swing target (and the preview) at `time`, zero in
      double support (m); `footstep_pos` holds the nominal footsteps.
    swing_offset: (3,) the shift the swing trajectory retargets by: `step_offset` through a
      critically damped filter (`step_adjustment_omega`), so that the swing foot's position and
      velocity stay continuous when the step adjustment jumps (a push) (m).
    swing_offset_rate: (3,) its rate (m/s).
  """

  time: jax.Array
  cycle_start: jax.Array
  ds_duration: jax.Array
  stance_side: jax.Array
  footstep_pos: jax.Array
  footstep_yaw: jax.Array
  plan: dcm_lib.DcmPlan
  blend_start: jax.Array
  blend_offset: jax.Array
  blend_rate: jax.Array
  com: jax.Array
  dcm: jax.Array
  command: jax.Array
  n_steps: jax.Array
  step_offset: jax.Array
  swing_offset: jax.Array
  swing_offset_rate: jax.Array


class References(NamedTuple):
  """What the planner hands to the whole-body controller at one tick (rows: 0 left, 1 right).

  Attributes:
    dcm: (3,) xi_ref (m).
    dcm_dot: (3,) xi_dot_ref = (xi_ref - v_ref) / b (m/s).
    vrp: (3,) v_ref (m).
    com: (3,) CoM reference x_ref (m).
    com_vel: (3,) x_dot_ref = -(x_ref - xi_ref) / b (m/s).
    com_acc: (3,) x_ddot_ref = (xi_dot_ref - x_dot_ref) / b (m/s^2).
    foot_pos: (2, 3) foot (sole site) positions (m).
    foot_vel: (2, 3) foot velocities (m/s); zero for a stance foot.
    foot_acc: (2, 3) foot accelerations (m/s^2).
    foot_yaw: (2,) foot yaws (rad).
    foot_yaw_rate: (2,) (rad/s).
    foot_yaw_acc: (2,) (rad/s^2).
    in_stance: (2,) 1.0 where the foot should carry load (both in double support), else 0.0.
    stance_side: () int32, the single-support stance foot of the current step (0 left, 1 right).
    double_support: () bool.
    phase_progress: () progress in [0, 1] through the current phase (DS or SS).
    swing_progress: () progress in [0, 1] of the swing foot (0 in double support).
    time_to_touchdown: () time left until the scheduled touchdown (s).
    touchdown: () bool, a touchdown (and replan) happened at this tick.
    footsteps: (N + 2, 3) lift-off, stance and preview footsteps (m), step adjustment included.
    footstep_yaw: (N + 2,) their yaws (rad).
    command: (3,) the command after clipping.
    command_clipped: () bool, the given command was outside the configured limits.
  """

  dcm: jax.Array
  dcm_dot: jax.Array
  vrp: jax.Array
  com: jax.Array
  com_vel: jax.Array
  com_acc: jax.Array
  foot_pos: jax.Array
  foot_vel: jax.Array
  foot_acc: jax.Array
  foot_yaw: jax.Array
  foot_yaw_rate: jax.Array
  foot_yaw_acc: jax.Array
  in_stance: jax.Array
  stance_side: jax.Array
  double_support: jax.Array
  phase_progress: jax.Array
  swing_progress: jax.Array
  time_to_touchdown: jax.Array
  touchdown: jax.Array
  footsteps: jax.Array
  footstep_yaw: jax.Array
  command: jax.Array
  command_clipped: jax.Array


def _lift(cfg, points: jax.Array) -> jax.Array:
  """VRP waypoints: ground points lifted by Delta z."""
  return points + jnp.array([0.0, 0.0, cfg.com_height], points.dtype)


def _make_plan(cfg, ds_start: jax.Array, footstep_pos: jax.Array, ds_duration) -> dcm_lib.DcmPlan:
  """VRP waypoints [DS start, F1, F1, F2, F2, ...] and durations [DS, SS, DS, SS, ...]."""
  dtype = footstep_pos.dtype
  ground = jnp.concatenate([ds_start[None], jnp.repeat(footstep_pos[1:], 2, axis=0)], axis=0)
  pair = jnp.array([cfg.double_support_duration, cfg.single_support_duration], dtype)
  durations = jnp.tile(pair, cfg.n_preview_steps + 1).at[0].set(ds_duration)
  return dcm_lib.make_plan(_lift(cfg, ground), durations, jnp.asarray(cfg.b, dtype))


def _blend(cfg, state: PlannerState, t):
  """The replan blend's DCM offset and its rate at time t (a cubic Hermite fading to zero)."""
  duration = cfg.blend_duration
  u = jnp.clip((t - state.blend_start) / duration, 0.0, 1.0)
  h00 = (2.0 * u - 3.0) * u * u + 1.0
  h10 = ((u - 2.0) * u + 1.0) * u
  dh00 = 6.0 * u * (u - 1.0)
  dh10 = (3.0 * u - 4.0) * u + 1.0
  offset = h00 * state.blend_offset + duration * h10 * state.blend_rate
  rate = dh00 / duration * state.blend_offset + dh10 * state.blend_rate
  return offset, rate


def _plan_at(cfg, plan: dcm_lib.DcmPlan, tau):
  """(xi, xi_dot, v) of a plan at tau since its start; before it (tau < 0) the VRP rests on the
  first waypoint and eq. (3) runs backwards from the plan's first boundary value."""
  b = cfg.b
  xi, xi_dot, vrp = dcm_lib.evaluate_plan(plan, b, tau)
  hold_xi = plan.vrp[0] + jnp.exp(jnp.minimum(tau, 0.0) / b) * (plan.dcm[0] - plan.vrp[0])
  before = tau < 0.0
  xi = jnp.where(before, hold_xi, xi)
  vrp = jnp.where(before, plan.vrp[0], vrp)
  xi_dot = jnp.where(before, (hold_xi - plan.vrp[0]) / b, xi_dot)
  return xi, xi_dot, vrp


def _plan_start(state: PlannerState):
  """Start time of the state's plan: its double support, `plan.durations[0]` before the single
  support. After an early touchdown that is later than `cycle_start`, and until then the VRP
  rests on the old stance foot, where eq. (3) continues the old single support exactly."""
  return state.cycle_start + state.ds_duration - state.plan.durations[0]


def _evaluate_plan(cfg, state: PlannerState, t):
  """(xi, xi_dot, v) of the state's plan alone at time t."""
  return _plan_at(cfg, state.plan, t - _plan_start(state))


def _dcm_reference(cfg, state: PlannerState, t):
  """(xi, xi_dot, v) of the state's plan plus its blend at time t; eq. (2) holds for the sum."""
  b = cfg.b
  xi, xi_dot, vrp = _evaluate_plan(cfg, state, t)
  offset, rate = _blend(cfg, state, t)
  # The blend is a DCM offset with its own VRP offset offset - b rate, so eq. (2) still holds.
  return xi + offset, xi_dot + rate, vrp + offset - b * rate


def _with_blend(cfg, state: PlannerState, xi_target, vrp_target, t) -> PlannerState:
  """Sets a blend that makes the state's DCM and VRP equal the targets at time t."""
  b = cfg.b
  xi, _, vrp = _evaluate_plan(cfg, state, t)
  d_xi = xi_target - xi
  d_vrp = vrp_target - vrp
  return state._replace(blend_start=t, blend_offset=d_xi, blend_rate=(d_xi - d_vrp) / b)


def init(cfg, foot_pos: jax.Array, foot_yaw: jax.Array, t=0.0, command=None,
         com=None) -> PlannerState:
  """A planner standing in double support at time t, about to start walking.

  The DCM and CoM start at rest above the feet's centre (or at `com`), with VRP = DCM. The first
  swing foot is the one on the side the command moves towards: left for vy > 0, right for vy < 0,
  and for vy = 0 left unless wz < 0.

  Args:
    cfg: a `PlannerConfig` (static).
    foot_pos: (2, 3) current sole positions, row 0 left, row 1 right (m, world frame).
    foot_yaw: (2,) current foot yaws (rad).
    t: start time (s).
    command: (3,) first command (vx, vy, wz); default zero (steps in place).
    com: optional (3,) current CoM (m); default the feet's centre lifted by Delta z.

  Returns:
    A `PlannerState`; its dtype follows `foot_pos` (float32 unless x64 is on).
  """
  foot_pos = jnp.asarray(foot_pos)
  dtype = jnp.result_type(foot_pos.dtype, float)
  foot_pos = foot_pos.astype(dtype)
  foot_yaw = jnp.asarray(foot_yaw, dtype)
  t = jnp.asarray(t, dtype)
  command = jnp.zeros((3,), dtype) if command is None else jnp.asarray(command, dtype)
  command, _ = clip_command(cfg, command)

  first_swing = jnp.where(command[1] > 0, LEFT,
                          jnp.where(command[1] < 0, RIGHT,
                                    jnp.where(command[2] < 0, RIGHT, LEFT))).astype(jnp.int32)
  stance = (1 - first_swing).astype(jnp.int32)
  stance_pos, stance_yaw = foot_pos[stance], foot_yaw[stance]
  # Unwrap the swing foot's yaw next to the stance foot's, so later yaw references never jump
  # by 2 pi.
  swing_yaw = stance_yaw + wrap_angle(foot_yaw[first_swing] - stance_yaw)
  ahead_pos, ahead_yaw = plan_footsteps(cfg, stance_pos, stance_yaw, stance, command,
                                        cfg.n_preview_steps)
  footstep_pos = jnp.concatenate([foot_pos[first_swing][None], stance_pos[None], ahead_pos])
  footstep_yaw = jnp.concatenate([swing_yaw[None], stance_yaw[None], ahead_yaw])

  if com is None:
    ground = jnp.mean(foot_pos, axis=0)
    com0 = _lift(cfg, ground)
  else:
    com0 = jnp.asarray(com, dtype)
    ground = com0 - jnp.array([0.0, 0.0, cfg.com_height], dtype)
  ds_duration = jnp.asarray(cfg.start_double_support_duration, dtype)
  plan = _make_plan(cfg, ground, footstep_pos, ds_duration)
  zeros3 = jnp.zeros((3,), dtype)
  state = PlannerState(
      time=t, cycle_start=t, ds_duration=ds_duration, stance_side=stance,
      footstep_pos=footstep_pos, footstep_yaw=footstep_yaw, plan=plan, blend_start=t,
      blend_offset=zeros3, blend_rate=zeros3, com=com0, dcm=com0, command=command,
      n_steps=jnp.zeros((), jnp.int32), step_offset=zeros3, swing_offset=zeros3,
      swing_offset_rate=zeros3)
  # Standing at rest: xi = x = v at the start.
  return _with_blend(cfg, state, com0, com0, t)


def _replan(cfg, state: PlannerState, command: jax.Array, t_touchdown, t_scheduled,
            foot_pos: jax.Array | None = None) -> PlannerState:
  """The state after the swing foot lands at `t_touchdown` (<= `t_scheduled`).

  An early touchdown starts the double support at once but keeps the rhythm: the new plan's
  double support starts at the scheduled time, and until then its VRP stays on the old stance
  foot, as the old plan had it; so landing early shifts neither the DCM nor the VRP.

  The swing foot lands on its target plus the step adjustment, or where `foot_pos` (2, 3) says
  (then the stance foot, the new double support's start, is taken from it too). The preview
  follows from the landed foot. The DCM and VRP mismatch between the old plan and a new plan
  over the nominal footsteps is blended out as usual; the part of the new plan's change that
  comes from displaced footsteps is not, so the plan after touchdown matches the feet.
  """
  pos, yaw = state.footstep_pos, state.footstep_yaw
  stance = (1 - state.stance_side).astype(jnp.int32)
  plan_ds = jnp.asarray(cfg.double_support_duration, pos.dtype)
  ds_duration = plan_ds + (t_scheduled - t_touchdown)

  def plan_from(prev, landed):
    ahead_pos, ahead_yaw = plan_footsteps(cfg, landed, yaw[2], stance, command,
                                          cfg.n_preview_steps)
    footstep_pos = jnp.concatenate([prev[None], landed[None], ahead_pos])
    footstep_yaw = jnp.concatenate([yaw[1:3], ahead_yaw])
    return footstep_pos, footstep_yaw, _make_plan(cfg, prev, footstep_pos, plan_ds)

  prev, landed = pos[1], pos[2] + state.swing_offset  # where the swing trajectory ends
  if foot_pos is not None:
    foot_pos = jnp.asarray(foot_pos, pos.dtype)
    # Flat floor: the heights stay the planned ones, contact detection has a tolerance.
    prev = jnp.concatenate([foot_pos[state.stance_side, :2], pos[1, 2:]])
    landed = jnp.concatenate([foot_pos[stance, :2], pos[2, 2:]])
  footstep_pos, footstep_yaw, plan = plan_from(prev, landed)
  _, _, nominal = plan_from(pos[1], pos[2])
  # eq. (3) is linear in the waypoints: this is the new plan's change from the displacement.
  tau = t_touchdown - t_scheduled
  xi_new, _, vrp_new = _plan_at(cfg, plan, tau)
  xi_nominal, _, vrp_nominal = _plan_at(cfg, nominal, tau)
  d_xi, d_vrp = xi_new - xi_nominal, vrp_new - vrp_nominal
  xi_old, _, vrp_old = _dcm_reference(cfg, state, t_touchdown)
  new = state._replace(
      cycle_start=t_touchdown, ds_duration=ds_duration, stance_side=stance,
      footstep_pos=footstep_pos, footstep_yaw=footstep_yaw, plan=plan, command=command,
      n_steps=state.n_steps + 1, step_offset=jnp.zeros_like(state.step_offset),
      swing_offset=jnp.zeros_like(state.step_offset),
      swing_offset_rate=jnp.zeros_like(state.step_offset))
  return _with_blend(cfg, new, xi_old + d_xi, vrp_old + d_vrp, t_touchdown)


def step_adjustment(cfg, state: PlannerState, dcm_error: jax.Array, t) -> jax.Array:
  """Step adjustment: the swing target's shift for a DCM error e_xi = xi - xi_ref at time t.

  In single support the VRP stays on the stance foot, so an error grows as
  e_xi(T) = e_xi(t) exp((T - t) / b) until the scheduled touchdown T (eq. 2). Moving the next
  footstep and all after it by Delta moves the next plan's DCM at touchdown by (1 - alpha) Delta,
  with alpha = alpha(0) of eq. (3) over the next double support. So

    Delta = clip(K e_xi(t) exp((T - t) / b) / (1 - alpha), +-limit),

  per axis of the stance foot's frame, makes the plan after touchdown start at the projected DCM
  (K = `cfg.step_adjustment`, limit = `cfg.max_step_adjustment`). Under the open-loop dynamics
  Delta stays constant through the swing: it only moves when the error does something the
  projection did not foresee. Zero in double support.

  Args:
    cfg: a `PlannerConfig` (static).
    state: `PlannerState` at t (after any touchdown).
    dcm_error: (3,) xi - xi_ref at t (m).
    t: scalar time (s).

  Returns:
    (3,) shift of the swing target (m), horizontal.
  """
  dtype = state.footstep_pos.dtype
  b = cfg.b
  ss_start = state.cycle_start + state.ds_duration
  time_to_touchdown = jnp.clip(ss_start + cfg.single_support_duration - t, 0.0,
                               cfg.single_support_duration)
  e_touchdown = dcm_error[:2] * jnp.exp(time_to_touchdown / b)
  yaw = state.footstep_yaw[1]
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])  # stance foot frame -> world
  alpha, _, _ = dcm_lib.dcm_coefficients(jnp.asarray(cfg.double_support_duration, dtype), b,
                                         jnp.zeros((), dtype))
  gain = jnp.asarray(cfg.step_adjustment, dtype) / (1.0 - alpha)
  limit = jnp.asarray(cfg.max_step_adjustment, dtype)
  shift = rot @ jnp.clip(gain * (rot.T @ e_touchdown), -limit, limit)
  in_single_support = t >= ss_start
  return jnp.where(in_single_support, jnp.concatenate([shift, jnp.zeros((1,), dtype)]), 0.0)


def _foot_references(cfg, state: PlannerState, t, swing_offset_acc):
  """Feet pose, rates and the contact schedule at time t (`swing_offset_acc`: (3,) m/s^2)."""
  dtype = state.footstep_pos.dtype
  t_ss = cfg.single_support_duration
  tau = t - state.cycle_start
  double_support = tau < state.ds_duration
  tau_swing = jnp.clip(tau - state.ds_duration, 0.0, t_ss)
  swing_progress = jnp.where(double_support, 0.0, tau_swing / t_ss)
  phase_progress = jnp.where(double_support, jnp.clip(tau / state.ds_duration, 0.0, 1.0),
                             swing_progress)
  pos, yaw = state.footstep_pos, state.footstep_yaw
  # A step adjustment retargets the polynomial from lift-off to a moving end point: the filtered
  # shift, which is C1, so the swing foot's position and velocity are continuous.
  s_pos, s_vel, s_acc, s_yaw, s_yaw_rate, s_yaw_acc = swing_trajectory(
      pos[0], pos[2] + state.swing_offset, yaw[0], yaw[2], cfg.swing_height, t_ss, tau_swing,
      end_vel=state.swing_offset_rate, end_acc=swing_offset_acc)

  is_stance = jnp.arange(2) == state.stance_side  # (2,), the single-support foot
  zeros3 = jnp.zeros((3,), dtype)
  pick3 = lambda a, b: jnp.where(is_stance[:, None], a[None], b[None])
  pick = lambda a, b: jnp.where(is_stance, a, b)
  in_stance = jnp.where(double_support, jnp.ones((2,), dtype), is_stance.astype(dtype))
  return dict(
      foot_pos=pick3(pos[1], s_pos), foot_vel=pick3(zeros3, s_vel), foot_acc=pick3(zeros3, s_acc),
      foot_yaw=pick(yaw[1], s_yaw), foot_yaw_rate=pick(0.0, s_yaw_rate),
      foot_yaw_acc=pick(0.0, s_yaw_acc), in_stance=in_stance, stance_side=state.stance_side,
      double_support=double_support, phase_progress=phase_progress.astype(dtype),
      swing_progress=swing_progress.astype(dtype),
      time_to_touchdown=state.cycle_start + state.ds_duration + t_ss - t)


def _filter_swing_offset(cfg, state: PlannerState, h):
  """Advances the critically damped filter y'' = -2 w y' - w^2 (y - u) of the swing target's
  shift towards u = `step_offset` by h seconds, exactly for a u held over h.

  Returns (state, (3,) the filtered shift's acceleration).
  """
  w = cfg.step_adjustment_omega
  y0 = state.swing_offset - state.step_offset
  r0 = state.swing_offset_rate
  decay = jnp.exp(-w * h)
  y = (y0 + (r0 + w * y0) * h) * decay
  r = (r0 - w * (r0 + w * y0) * h) * decay
  state = state._replace(swing_offset=state.step_offset + y, swing_offset_rate=r)
  return state, -2.0 * w * r - w * w * y


def step(cfg, state: PlannerState, command: jax.Array, t, contact_events=None, dcm=None,
         foot_pos=None):
  """Advances the planner to time t and returns the references there.

  Args:
    cfg: a `PlannerConfig` (static).
    state: `PlannerState` from `init` or the last `step`.
    command: (3,) (vx, vy, wz) in the heading frame (m/s, m/s, rad/s); clipped to the limits,
      which `references.command_clipped` reports. It shapes the footsteps from the next replan.
    t: scalar time (s), >= `state.time`; call at the control rate (at most one touchdown is
      processed per call).
    contact_events: optional (2,) bool, per foot (0 left), True when the foot touched down. A
      swing foot's event after `touchdown_min_progress` of its swing ends the step early.
    dcm: optional (3,) measured DCM x + b x_dot (eq. 1). Given, single support adjusts the swing
      target by the projected DCM error (`step_adjustment`, gains `cfg.step_adjustment`).
    foot_pos: optional (2, 3) measured sole positions. Given, a touchdown replans from them.

  Returns:
    (state, references): the new `PlannerState` and the `References` at t. Without `dcm` and
    `foot_pos` the plan is the open-loop one.
  """
  dtype = state.com.dtype
  t = jnp.asarray(t, dtype)
  command, clipped = clip_command(cfg, jnp.asarray(command, dtype))
  if contact_events is None:
    contact_events = jnp.zeros((2,), bool)
  contact_events = jnp.asarray(contact_events).astype(bool)

  ss_start = state.cycle_start + state.ds_duration
  scheduled = ss_start + cfg.single_support_duration
  swing_progress = (t - ss_start) / cfg.single_support_duration
  swing_side = 1 - state.stance_side
  early = (contact_events[swing_side] & (t >= ss_start)
           & (swing_progress >= cfg.touchdown_min_progress))
  touchdown = early | (t >= scheduled)
  # Both branches are computed; `where` keeps the shapes fixed under vmap.
  replanned = _replan(cfg, state, command, jnp.minimum(t, scheduled), scheduled, foot_pos)
  state = jax.tree.map(lambda a, b: jnp.where(touchdown, a, b), replanned, state)

  b = cfg.b
  xi, xi_dot, vrp = _dcm_reference(cfg, state, t)
  if dcm is not None:
    state = state._replace(step_offset=step_adjustment(
        cfg, state, jnp.asarray(dcm, dtype) - xi, t))
  h = jnp.maximum(t - state.time, 0.0)
  state, swing_offset_acc = _filter_swing_offset(cfg, state, h)
  com = dcm_lib.com_update(state.com, state.dcm, xi, h, b)
  com_vel = (xi - com) / b
  com_acc = (xi_dot - com_vel) / b
  feet = _foot_references(cfg, state, t, swing_offset_acc)
  state = state._replace(time=t, com=com, dcm=xi)
  refs = References(
      dcm=xi, dcm_dot=xi_dot, vrp=vrp, com=com, com_vel=com_vel, com_acc=com_acc,
      touchdown=touchdown, footsteps=state.footstep_pos.at[2:].add(state.step_offset),
      footstep_yaw=state.footstep_yaw, command=command, command_clipped=clipped, **feet)
  return state, refs


def rollout(cfg, state: PlannerState, commands: jax.Array, times: jax.Array,
            contact_events: jax.Array | None = None, dcm: jax.Array | None = None,
            foot_pos: jax.Array | None = None):
  """`step` over a time series with `lax.scan`.

  Args:
    cfg: a `PlannerConfig` (static).
    state: initial `PlannerState`.
    commands: (T, 3) commands.
    times: (T,) times (s), increasing.
    contact_events: optional (T, 2) bool.
    dcm: optional (T, 3) measured DCMs (see `step`).
    foot_pos: optional (T, 2, 3) measured sole positions (see `step`).

  Returns:
    (state, references) with every `References` field stacked along a leading (T,) axis.
  """
  dtype = state.com.dtype
  times = jnp.asarray(times, dtype)
  commands = jnp.asarray(commands, dtype)
  if contact_events is None:
    contact_events = jnp.zeros(times.shape + (2,), bool)

  def body(s, x):
    c, t, e, xi, feet = x
    return step(cfg, s, c, t, e, xi, feet)

  return jax.lax.scan(body, state, (commands, times, contact_events, dcm, foot_pos))


class Planner(NamedTuple):
  """The planner's pure functions with the config bound (optax style).

  Attributes:
    init: (foot_pos (2, 3), foot_yaw (2,), t=0., command=None, com=None) -> PlannerState.
    step: (state, command (3,), t, contact_events (2,) | None, dcm (3,) | None,
      foot_pos (2, 3) | None) -> (PlannerState, References).
    rollout: (state, commands (T, 3), times (T,), contact_events (T, 2) | None,
      dcm (T, 3) | None, foot_pos (T, 2, 3) | None) -> (PlannerState, References over T).
  """

  init: callable
  step: callable
  rollout: callable


def make_planner(cfg) -> Planner:
  """Binds a `PlannerConfig` into `init`, `step` and `rollout` (not jitted; jit or vmap them)."""

  def _init(foot_pos, foot_yaw, t=0.0, command=None, com=None):
    return init(cfg, foot_pos, foot_yaw, t, command, com)

  def _step(state, command, t, contact_events=None, dcm=None, foot_pos=None):
    return step(cfg, state, command, t, contact_events, dcm, foot_pos)

  def _rollout(state, commands, times, contact_events=None, dcm=None, foot_pos=None):
    return rollout(cfg, state, commands, times, contact_events, dcm, foot_pos)

  return Planner(_init, _step, _rollout)


def standing_feet(robot):
  """(foot_pos (2, 3), foot_yaw (2,)) of a `robots.Robot` at its home pose, as numpy arrays."""
  import mujoco
  import numpy as np

  model = robot.mj_model
  data = mujoco.MjData(model)
  data.qpos[:] = robot.home_qpos
  mujoco.mj_forward(model, data)
  ids = [robot.foot_site_ids[s] for s in ("left", "right")]
  pos = np.array([data.site_xpos[i] for i in ids])
  mats = [data.site_xmat[i].reshape(3, 3) for i in ids]
  yaw = np.array([np.arctan2(m[1, 0], m[0, 0]) for m in mats])
  return pos, yaw
