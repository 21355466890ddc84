"""The walking controller (DCM planner + whole-body QP) and its timing.

Physics at 1 kHz (`SIM_DT`), control at 200 Hz (`CTRL_DT`, every `SUBSTEPS` physics steps), torques
held between control ticks. `WalkingController.step(planner_state, dyn, command, t)` is one pure,
jittable control tick; `run_mujoco` steps C MuJoCo with it (the dynamics pytree from
`wbc_jax.dynamics.from_mujoco`) and `run_mjx` runs the whole loop, physics included, in JAX.
`summarize` turns a run's `Log` into the walking CLI's JSON (`python -m wbc_jax.walk`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import mjx_dcm
from wbc_jax import controller
from wbc_jax import dynamics
from wbc_jax import render

SIM_DT = 0.001
SUBSTEPS = 5  # 1 kHz physics, 200 Hz control
CTRL_DT = SIM_DT * SUBSTEPS
CONTACT_HEIGHT = 0.002  # m: a sole point this close to the (flat) floor is touching it


def parse_commands(text: str) -> list[tuple[float, np.ndarray]]:
  """"VX,VY,WZ[;T2:VX,VY,WZ...]" -> [(t_start, (3,)), ...] sorted by time.

  Raises:
    ValueError: malformed text, or a time or velocity that is not a finite number.
  """
  out = []
  for i, part in enumerate(p for p in text.split(";") if p.strip()):
    if ":" in part:
      t, vals = part.split(":", 1)
      t = _finite(t, f"command segment {part!r}: the start time")
    elif i == 0:
      t, vals = 0.0, part
    else:
      raise ValueError(f"command segment {part!r} needs a start time 'T:VX,VY,WZ'")
    v = [_finite(x, f"command {vals!r}: each of VX,VY,WZ") for x in vals.split(",")]
    if len(v) != 3:
      raise ValueError(f"command {vals!r} must have three values VX,VY,WZ")
    out.append((t, np.array(v)))
  if not out:
    raise ValueError("empty command")
  out.sort(key=lambda x: x[0])
  if out[0][0] > 0:
    out.insert(0, (0.0, np.zeros(3)))
  return out


def _finite(text: str, what: str) -> float:
  try:
    value = float(text)
  except ValueError:
    value = math.nan
  if not math.isfinite(value):
    raise ValueError(f"{what} must be a finite number, got {text.strip()!r}")
  return value


def out_of_range_commands(schedule, planner_cfg: mjx_dcm.PlannerConfig) -> list[str]:
  """Warnings for the commands of `schedule` (`parse_commands`) outside the planner's range.

  The planner clips every command to vx in [min_vx, max_vx], |vy| <= max_vy, |wz| <= max_wz
  (`mjx_dcm.clip_command`); each warning names the command, that range and the clipped command.
  """
  vx_max, vy_max, wz_max = planner_cfg.max_command
  lo = np.array([planner_cfg.min_vx, -vy_max, -wz_max])
  hi = np.array([vx_max, vy_max, wz_max])
  where = (f"vx in [{lo[0]:g}, {hi[0]:g}] m/s, |vy| <= {vy_max:g} m/s, |wz| <= {wz_max:g} rad/s")
  out = []
  for t, cmd in schedule:
    clipped = np.clip(cmd, lo, hi)
    if np.any(clipped != cmd):
      out.append(f"command {','.join(f'{c:g}' for c in cmd)} (from t = {t:g} s) is outside the "
                 f"planner's range ({where}); it walks at "
                 f"{','.join(f'{c:g}' for c in clipped)} instead")
  return out


def command_at(schedule, t: float) -> np.ndarray:
  cmd = schedule[0][1]
  for t0, c in schedule:
    if t >= t0:
      cmd = c
  return cmd


def task_references(refs: mjx_dcm.References) -> controller.TaskReferences:
  """The WBC's view of the planner's references."""
  return controller.TaskReferences(dcm=refs.dcm, vrp=refs.vrp, foot_pos=refs.foot_pos,
                                   foot_vel=refs.foot_vel, foot_acc=refs.foot_acc,
                                   foot_yaw=refs.foot_yaw, foot_yaw_rate=refs.foot_yaw_rate,
                                   stance=refs.in_stance)


@dataclasses.dataclass(frozen=True)
class WalkingController:
  """Planner + WBC bound to one robot: `step(planner_state, dyn, command, t)`, pure and jittable."""

  planner_cfg: mjx_dcm.PlannerConfig
  wbc_cfg: controller.WBCConfig
  spec: dynamics.DynamicsSpec

  @classmethod
  def for_robot(cls, robot, planner_overrides=None, wbc_overrides=None):
    pcfg = mjx_dcm.PlannerConfig.from_robot(robot, **(planner_overrides or {}))
    wcfg = controller.WBCConfig.for_robot(robot, **(wbc_overrides or {}))
    return cls(pcfg, wcfg, dynamics.DynamicsSpec.from_robot(robot))

  def init(self, dyn: dynamics.Dynamics, t=0.0):
    yaw = jnp.arctan2(dyn.foot_rot[:, 1, 0], dyn.foot_rot[:, 0, 0])
    return mjx_dcm.init(self.planner_cfg, dyn.foot_pos, yaw, t, com=dyn.com)

  def plan(self, planner_state, dyn: dynamics.Dynamics, command, t):
    """Advances the planner to t with the touchdowns and the state seen in `dyn`.

    The measured DCM xi = x + b x_dot (eq. 1) drives the step adjustment in single support, and
    the measured soles are where a touchdown replans from (see `mjx_dcm.step`).

    Args:
      planner_state: `mjx_dcm.PlannerState`.
      dyn: `Dynamics` of the state the controller acts on (com, com_vel, foot_pos, contact_pos).
      command: (3,) (vx, vy, wz).
      t: scalar time (s).

    Returns:
      (planner_state, References).
    """
    touching = jnp.any(dyn.contact_pos[..., 2] < CONTACT_HEIGHT, axis=-1)  # (2,)
    dcm = dyn.com + self.planner_cfg.b * dyn.com_vel
    return mjx_dcm.step(self.planner_cfg, planner_state, command, t, touching, dcm, dyn.foot_pos)

  def step(self, planner_state, dyn: dynamics.Dynamics, command, t, mu=None):
    """One control tick. Returns (planner_state, torques (nu,), Diagnostics, References)."""
    planner_state, refs = self.plan(planner_state, dyn, command, t)
    tau, diag = controller.control(dyn, task_references(refs), self.wbc_cfg, mu)
    return planner_state, tau, diag, refs


class Log(NamedTuple):
  time: np.ndarray
  dcm_error: np.ndarray
  foot_error: np.ndarray  # (T, 2)
  base_pos: np.ndarray  # (T, 3)
  base_yaw: np.ndarray
  command: np.ndarray  # (T, 3), the clipped command in effect (the planner's last replan)
  fallback: np.ndarray
  saturation: np.ndarray


def yaw_of_quat(q):
  """Yaw (rad) of a wxyz quaternion."""
  w, x, y, z = q
  return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def fell(robot, qpos) -> bool:
  return (not np.all(np.isfinite(qpos))) or qpos[2] < 0.6 * robot.home_qpos[2]


def run_mujoco(robot, ctl: WalkingController, schedule, seconds, frames=None, fps=30,
               on_tick=None):
  """Steps C MuJoCo with the jitted controller. Returns (Log, fell, survived_s).

  `on_tick(dyn, refs)`, if given, sees each tick's dynamics pytree and planner references.
  `frames`, if a list, gets rendered frames at about `fps` (needs offscreen GL).
  """
  m = robot.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  step = jax.jit(ctl.step)
  dynamics.forward_mujoco(m, d)
  ps = jax.jit(ctl.init)(dynamics.from_mujoco(m, d, ctl.spec))
  rows = []
  n_ctrl = int(round(seconds / CTRL_DT))
  renderer = render.renderer(m) if frames is not None else None
  for k in range(n_ctrl):
    t = k * SIM_DT * SUBSTEPS
    dynamics.forward_mujoco(m, d)
    dyn = dynamics.from_mujoco(m, d, ctl.spec)
    cmd = command_at(schedule, t)
    ps, tau, diag, refs = step(ps, dyn, jnp.asarray(cmd, jnp.float32), t)
    if on_tick is not None:
      on_tick(dyn, refs)
    d.ctrl[:] = np.asarray(tau)
    rows.append((t, float(diag.dcm_error), np.asarray(diag.foot_error), d.qpos[:3].copy(),
                 yaw_of_quat(d.qpos[3:7]), np.asarray(ps.command), bool(diag.fallback),
                 float(diag.saturation)))
    for _ in range(SUBSTEPS):
      mujoco.mj_step(m, d)
    if renderer is not None and k % max(1, int(round(1 / (fps * SIM_DT * SUBSTEPS)))) == 0:
      frames.append(render.frame(renderer, m, d))
    if fell(robot, d.qpos):
      return _log(rows), True, t + CTRL_DT
  return _log(rows), False, seconds


def run_mjx(robot, ctl: WalkingController, schedule, seconds, frames=None, fps=30):
  """The whole loop in JAX on MJX (one env). Returns (Log, fell, survived_s)."""
  from mujoco import mjx
  m = robot.mj_model
  mx = mjx.put_model(m)
  d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(robot.home_qpos))
  n_ctrl = int(round(seconds / CTRL_DT))
  times = np.arange(n_ctrl) * SIM_DT * SUBSTEPS
  cmds = np.stack([command_at(schedule, t) for t in times]).astype(np.float32)

  def tick(carry, x):
    d, ps = carry
    t, cmd = x
    d = dynamics.forward_mjx(mx, d)
    dyn = dynamics.from_mjx(mx, d, ctl.spec)
    ps, tau, diag, refs = ctl.step(ps, dyn, cmd, t)
    d = d.replace(ctrl=tau)
    d = jax.lax.fori_loop(0, SUBSTEPS, lambda _, d: mjx.step(mx, d), d)
    out = (t, diag.dcm_error, diag.foot_error, d.qpos, ps.command, diag.fallback,
           diag.saturation)
    return (d, ps), out

  @jax.jit
  def rollout(d):
    d1 = dynamics.forward_mjx(mx, d)
    ps = ctl.init(dynamics.from_mjx(mx, d1, ctl.spec))
    (d, _), out = jax.lax.scan(tick, (d, ps), (jnp.asarray(times, jnp.float32), cmds))
    return out

  t, dcm_err, foot_err, qpos, cmd, fb, sat = jax.device_get(rollout(d0))
  qpos = np.asarray(qpos)
  bad = np.array([fell(robot, q) for q in qpos])
  n = int(np.argmax(bad)) + 1 if bad.any() else len(t)
  log = Log(np.asarray(t)[:n], np.asarray(dcm_err)[:n], np.asarray(foot_err)[:n], qpos[:n, :3],
            np.array([yaw_of_quat(q[3:7]) for q in qpos[:n]]), np.asarray(cmd)[:n],
            np.asarray(fb)[:n], np.asarray(sat)[:n])
  if frames is not None:
    renderer = render.renderer(m)
    dd = mujoco.MjData(m)
    every = max(1, int(round(1 / (fps * SIM_DT * SUBSTEPS))))
    for q in qpos[:n:every]:
      dd.qpos[:] = q
      mujoco.mj_forward(m, dd)
      frames.append(render.frame(renderer, m, dd))
  return log, bool(bad.any()), float(n * SIM_DT * SUBSTEPS)


def _log(rows) -> Log:
  cols = list(zip(*rows))
  return Log(*(np.asarray(c) for c in cols))


def summarize(log: Log, did_fall: bool, survived: float, seconds: float) -> dict:
  """The walking CLI's JSON: tracking, achieved velocity, QP health."""
  t = log.time
  # Achieved velocity in the heading frame, over the run (from the first to the last tick).
  skip = min(len(t) - 1, int(1.0 / CTRL_DT))  # ignore the first second (start-up)
  p, yaw = log.base_pos[skip:], log.base_yaw[skip:]
  dt = CTRL_DT
  v_world = np.diff(p[:, :2], axis=0) / dt
  c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
  vx = c * v_world[:, 0] + s * v_world[:, 1]
  vy = -s * v_world[:, 0] + c * v_world[:, 1]
  wz = np.diff(np.unwrap(yaw)) / dt
  achieved = [float(np.mean(vx)), float(np.mean(vy)), float(np.mean(wz))] if len(vx) else [0.0] * 3
  commanded = np.mean(log.command[skip:-1], axis=0) if len(vx) else np.zeros(3)
  return {
      "fell": bool(did_fall),
      "time_survived_s": round(float(survived), 3),
      "seconds": seconds,
      "dcm_error_cm_mean": round(100 * float(np.mean(log.dcm_error)), 3),
      "dcm_error_cm_max": round(100 * float(np.max(log.dcm_error)), 3),
      "foot_error_cm_mean": round(100 * float(np.mean(log.foot_error)), 3),
      "velocity_achieved": [round(x, 4) for x in achieved],
      "velocity_commanded": [round(float(x), 4) for x in commanded],
      "qp_fallbacks": int(np.sum(log.fallback)),
      "torque_saturation_share": round(float(np.mean(log.saturation)), 4),
  }
