"""Any MJCF biped as a `Robot` that the controller can run, with no per-robot code.

`import_mjcf(path)` reads the model and applies one set of rules:

* **Tree.** The floating base is the body of the model's one free joint. The feet are the two
  lowest bodies on different branches of the tree, on either side of the base (y > 0 is left, in
  the base frame of the reference pose: the `home` keyframe, else the first keyframe, else
  `qpos0`). A foot body is the nearest body at or above that lowest body with a joint, together
  with the bodies welded to it. A leg is the hinge chain from the two feet's common ancestor down
  to the foot; every other joint (arms, head, waist) keeps its actuator and is held by the
  posture task. The torso is the floating base body.
* **Joints.** In the reference base frame a hinge is a pitch, roll or yaw joint when its axis is
  within 30 degrees of y, x or z. The knee is the pitch joint between the first and the last
  (hip and ankle pitch) farthest from both. A leg with no roll joint below its knee has a line
  foot (toe and heel); otherwise the foot is flat (four corners).
* **Actuators.** Motors and position or velocity servos (fixed gain, no activation dynamics, a
  joint transmission) become torque motors: gear 1, no bias, ctrlrange = the symmetric torque
  limit, the smallest of the joint's actuatorfrcrange, the actuator's forcerange and a motor's
  ctrlrange times its gear.
* **Contacts.** The sole is the bounding box of the foot's colliding geoms (all its geoms when
  none collides) in the sole frame, the frame fixed to the foot that is level and faces the base's
  heading in the reference pose. Small spheres at its corners (flat) or at its toe and heel
  (line) touch the floor through explicit `<pair>`s; every other collision is off, and earlier
  pairs are removed. A horizontal plane at z = 0 is the floor; one is added when there is none.
  The sole site (the foot frame, where the planner rests the VRP) sits on the sole, in the middle
  of the range of centres of pressure that the ankle's torque limits can hold the robot's weight
  over (`_sole_centre`): the middle of the sole unless the ankle is weak.
* **Timestep.** The controller runs physics at `TIMESTEP` (1 ms, five steps per 200 Hz control
  tick): another timestep is converted, with a logged warning, or refused under `strict=True`.
* **Solver.** The constraint solver's iteration limits are capped at the authored robots'
  (`_biped.SOLVER_ITERATIONS`, `_biped.SOLVER_LS_ITERATIONS`: 8 and 8, logged when lowered).
  MJX steps a batch of envs until the slowest has converged or reached them, so MuJoCo's
  defaults (100 and 50) make a batch as slow as its hardest contact.
* **Home pose.** Bent knees: each knee flexes until its hip-to-ankle distance is
  `HOME_LEG_EXTENSION` of the straight leg's; hip and ankle joints then put each sole level,
  straight ahead, at its reference lateral offset, at the same height as the other, and both feet
  under the CoM (small damped least-squares IK). The base is upright, the soles rest on the floor
  and the other joints keep their reference angles. The model's keyframes are replaced by this
  `home`.
* **Gait.** `derive_gait`: from the CoM height, the leg length and the stance width.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from typing import Mapping, Sequence

import mujoco
import numpy as np

from robots import _biped
from robots._robot import (GaitParams, Robot, RobotError, RobotMetadata, SIDES, TIMESTEP,
                           build_robot)

_log = logging.getLogger(__name__)

HOME_LEG_EXTENSION = 0.88  # hip-to-ankle distance at home, share of the straight leg's
_AXIS_COS = math.cos(math.radians(30.0))  # a hinge within 30 deg of x / y / z is roll / pitch / yaw

# `derive_gait`'s rules: see its docstring.
STEP_PENDULUM_TIMES = 1.8  # step duration, in pendulum time constants sqrt(z0 / g)
DOUBLE_SUPPORT_FRACTION = 0.2
SWING_HEIGHT_PER_LEG = 0.09  # swing apex, share of the leg length
STEP_LENGTH_PER_LEG = 0.25  # longest forward step, share of the leg length

J, B, G, S, A = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM,
                 mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_ACTUATOR)
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)  # ints: numpy ints and MuJoCo's enums compare only
_FREE = int(mujoco.mjtJoint.mjJNT_FREE)  # by ==, not by != or `in`


def derive_gait(com_height: float, leg_length: float, stance_width: float,
                gravity: float = 9.81) -> GaitParams:
  """Default gait of a biped from its size alone (the linear inverted pendulum's scaling).

  * step_duration = `STEP_PENDULUM_TIMES` sqrt(z0 / g): one step lasts a fixed number of the
    pendulum's time constants 1/omega, omega = sqrt(g / z0) its natural frequency, so that the
    DCM diverges by the same factor exp(T omega) per step on every robot;
  * double_support_fraction = `DOUBLE_SUPPORT_FRACTION`;
  * swing_height = `SWING_HEIGHT_PER_LEG` L;
  * the longest step is `STEP_LENGTH_PER_LEG` L, which sets max vx = that / step_duration;
    max vy = vx / 2 and min vx = -vx / 2 (side and backward steps are shorter); max wz = vx / L,
    the turn whose feet, a leg length out, sweep at the forward speed limit.

  Mass does not enter: the pendulum's motion is the same for any mass.

  Args:
    com_height: z0, CoM height above the soles at home (m).
    leg_length: L, hip (pitch axis) to sole with the knee straight (m).
    stance_width: lateral distance between the soles' centres (m).
    gravity: |g| (m/s^2).

  Returns:
    `GaitParams`, rounded to 1 mm, 10 ms, 0.01 m/s and 0.01 rad/s.
  """
  if not (com_height > 0 and leg_length > 0 and stance_width > 0 and gravity > 0):
    raise RobotError(f"cannot derive a gait from com_height={com_height}, "
                     f"leg_length={leg_length}, stance_width={stance_width}, gravity={gravity}")
  step = STEP_PENDULUM_TIMES * math.sqrt(com_height / gravity)
  vx = STEP_LENGTH_PER_LEG * leg_length / step
  return GaitParams(
      step_duration=round(step, 2),
      double_support_fraction=DOUBLE_SUPPORT_FRACTION,
      stance_width=round(stance_width, 3),
      swing_height=round(SWING_HEIGHT_PER_LEG * leg_length, 3),
      max_command=(round(vx, 2), round(vx / 2, 2), round(vx / leg_length, 2)),
      min_vx=-round(vx / 2, 2))


@dataclasses.dataclass(frozen=True)
class _Leg:
  """One leg of the model as found (ids of the first compiled model)."""

  side: str
  joints: tuple  # hinge joint ids, hip to ankle
  foot: int  # foot body id
  foot_bodies: tuple  # the foot body and the bodies welded to it
  hip_pitch: int  # joint ids
  knee: int
  ankle_pitch: int
  ankle_roll: int  # the roll joint below the knee nearest the foot, -1 if none


def import_mjcf(path: str | os.PathLike | mujoco.MjSpec, *, name: str | None = None,
                leg_joints: Mapping[str, Sequence[str]] | None = None,
                foot_bodies: Mapping[str, str] | None = None, torso_body: str | None = None,
                imu_site: str | None = None, foot_type: str | None = None,
                gait: GaitParams | Mapping | None = None,
                terrain: _biped.Terrain | None = None, strict: bool = False) -> Robot:
  """Turns an MJCF biped into a `Robot` by the rules of the module docstring.

  Args:
    path: MJCF file (or an `mujoco.MjSpec`, which is edited in place).
    name: robot name (default: the file's stem, else the model's name).
    leg_joints: per side, the leg's hinge joint names from hip to ankle (default: found).
    foot_bodies: per side, the foot body name (default: the lowest bodies; with `leg_joints`
      alone, the body of each leg's last joint).
    torso_body: the body the WBC holds upright (default: the floating base).
    imu_site: the IMU site (default: a site named "imu", else one added at the base's origin).
    foot_type: "flat" or "line" (default: "line" for a leg without an ankle roll joint).
    gait: a `GaitParams`, or a dict of some of its fields that replace the derived ones.
    terrain: replaces the model's floor with this one (default: keep the model's floor plane,
      or add a plane).
    strict: refuse a model whose timestep is not `TIMESTEP` instead of converting it.

  Returns:
    A `Robot` whose model has torque motors, feet-only contact pairs and a `home` keyframe.

  Raises:
    RobotError: one line naming the element, for a model that does not compile, has no (or more
      than one) free joint, or legs that cannot be found; an actuator of another kind than a
      motor or a position or velocity servo on a joint; a joint that is driven by two actuators
      or has no force limit; a leg joint without an actuator; a name in the overrides that the
      model lacks; coinciding sole points; a timestep other than `TIMESTEP` under `strict`.
  """
  if isinstance(path, mujoco.MjSpec):
    spec = path
    name = name or spec.modelname or "robot"
  else:
    try:
      spec = mujoco.MjSpec.from_file(os.fspath(path))
    except Exception as e:  # MuJoCo raises ValueError for parse and compile errors
      raise RobotError(f"could not read {os.fspath(path)}: {_one_line(e)}") from e
    name = name or os.path.splitext(os.path.basename(os.fspath(path)))[0]
  if foot_type is not None and foot_type not in ("flat", "line"):
    raise RobotError(f"foot_type must be 'flat' or 'line', got {foot_type!r}")
  model = _compile(spec, name)
  # Spec elements by compiled id, taken now: editing the spec resets the ids.
  elements = {kind: {e.id: e for e in getattr(spec, kind)}
              for kind in ("bodies", "joints", "actuators", "geoms")}
  _check_timestep(model, name, strict)
  base = _floating_base(model)
  ref_qpos = _reference_qpos(model)
  data = mujoco.MjData(model)
  data.qpos[:] = ref_qpos
  mujoco.mj_kinematics(model, data)
  mujoco.mj_comPos(model, data)
  legs = _find_legs(model, data, base, leg_joints, foot_bodies)
  limits = _torque_limits(model, legs)
  torso = base if torso_body is None else _named(model, B, torso_body, "torso_body")
  if imu_site is not None:
    _named(model, S, imu_site, "imu_site")
  kind = foot_type or ("line" if any(legs[s].ankle_roll < 0 for s in SIDES) else "flat")
  joint_limit = {int(model.actuator_trnid[a, 0]): lim for a, lim in limits.items()}
  weight = float(np.sum(model.body_mass)) * (float(np.linalg.norm(model.opt.gravity)) or 9.81)

  # Sole frame (fixed to the foot, level and facing the heading in the reference pose) and the
  # sole's bounding box in it.
  heading = _yaw_matrix(data.xmat[base].reshape(3, 3))
  soles = {}
  for side in SIDES:
    leg = legs[side]
    R_foot = data.xmat[leg.foot].reshape(3, 3)
    R_fs = R_foot.T @ heading  # sole frame in the foot body's frame
    lo, hi = _sole_box(model, data, leg, heading)
    centre = _sole_centre(data, leg, heading, lo, hi, joint_limit, weight, kind)
    soles[side] = (R_fs, lo, hi, centre)
  points = {s: _sole_points(soles[s][1], soles[s][2], kind, s) for s in SIDES}
  for side in SIDES:
    _check_distinct_points(points[side], f"the {side} foot ('{_nm(model, B, legs[side].foot)}')")

  # Edit the spec: names, motors, timestep, collisions, floor, sites, pairs.
  _name_unnamed(spec, elements, legs, torso)
  spec.option.timestep = TIMESTEP
  _cap_solver(spec, name)
  _motors(elements["actuators"], limits)
  floor_name = _floor(spec, elements["geoms"], model, terrain)
  for pair in list(spec.pairs):
    spec.delete(pair)
  for key in list(spec.keys):
    spec.delete(key)
  bodies = elements["bodies"]
  taken = {"site": {x.name for x in spec.sites}, "geom": {g.name for g in spec.geoms}}
  foot_sites, contact = {}, {}
  friction = max([float(model.geom_friction[g, 0]) for g in _floor_geoms(model)] +
                 [float(model.geom_friction[g, 0]) for s in SIDES
                  for g in _foot_geoms(model, legs[s], colliding_only=True)] + [0.0]) or 1.0
  for side in SIDES:
    leg = legs[side]
    R_fs, lo, hi, centre = soles[side]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_fs.ravel())
    body = bodies[leg.foot]
    centre = R_fs @ np.array([centre[0], centre[1], lo[2]])
    foot_sites[side] = _unique(taken["site"], f"{side}_sole")
    body.add_site(name=foot_sites[side], pos=centre.tolist(), quat=quat.tolist(),
                  size=[0.01, 0, 0])
    names = []
    for k, (x, y) in enumerate(points[side]):
      n = _unique(taken["site"] | taken["geom"], f"{side}_sole_{k}")
      taken["site"].add(n)
      taken["geom"].add(n)
      p = R_fs @ np.array([x, y, lo[2]])
      body.add_site(name=n, pos=p.tolist(), quat=quat.tolist(), size=[0.005, 0, 0])
      body.add_geom(name=n, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                    size=[_biped.CONTACT_RADIUS, 0, 0],
                    pos=(p + _biped.CONTACT_RADIUS * R_fs[:, 2]).tolist(), contype=0,
                    conaffinity=0, mass=0, density=0, group=3, rgba=[0.1, 0.1, 0.1, 1])
      spec.add_pair(name=f"{n}_floor", geomname1=floor_name, geomname2=n, condim=3,
                    friction=[friction, friction, 0.005, 0.0001, 0.0001])
      names.append(n)
    contact[side] = tuple(names)
  torso_site = _unique(taken["site"], "torso")
  taken["site"].add(torso_site)
  bodies[torso].add_site(name=torso_site, size=[0.01, 0, 0])
  if imu_site is None:
    imu_site = "imu"
    if imu_site not in taken["site"]:
      bodies[base].add_site(name=imu_site, size=[0.01, 0, 0])
  # The home keyframe: a placeholder now, the home pose once the edited model can compute it.
  key = spec.add_key(name="home", qpos=ref_qpos.tolist(), qvel=[0.0] * model.nv,
                     ctrl=[0.0] * model.nu)
  model = _compile(spec, name)

  # Home pose, on the edited model (same joints and qpos layout).
  sole_ids = {s: mujoco.mj_name2id(model, S, foot_sites[s]) for s in SIDES}
  contact_ids = {s: [mujoco.mj_name2id(model, S, n) for n in contact[s]] for s in SIDES}
  home, legs_figures = _home_pose(model, ref_qpos, base, legs, sole_ids, contact_ids, kind)
  if terrain is not None and terrain.kind == "hfield":
    home[2] += _biped._max_elevation_near_origin(model, terrain, radius=0.5)
  key.qpos = home.tolist()
  model.key_qpos[0] = home  # the same as compiling again

  gait_params = _gait(model, home, base, sole_ids, contact_ids, legs_figures, gait)
  leg_names = {s: tuple(_nm(model, J, j) for j in legs[s].joints) for s in SIDES}
  in_legs = {j for s in SIDES for j in legs[s].joints}
  # The other actuated hinges that have a name (arms, head, waist): the posture task holds them.
  arms = tuple(mujoco.mj_id2name(model, J, j) for j in sorted(joint_limit)
               if j not in in_legs and model.jnt_type[j] == _HINGE
               and mujoco.mj_id2name(model, J, j))
  metadata = RobotMetadata(
      leg_joints=leg_names, foot_sites=foot_sites, contact_sites=contact, contact_geoms=contact,
      torso_body=_nm(model, B, torso), torso_site=torso_site, imu_site=imu_site, foot_type=kind,
      gait=gait_params, arm_joints=arms)
  return build_robot(name, model, metadata)


# Reading the model ---------------------------------------------------------------------------
def _one_line(e: Exception) -> str:
  return " ".join(str(e).split())


def _compile(spec: mujoco.MjSpec, name: str) -> mujoco.MjModel:
  try:
    return spec.compile()
  except Exception as e:  # MuJoCo raises ValueError with a multi-line message
    raise RobotError(f"{name}: the model does not compile: {_one_line(e)}") from e


def _nm(model, objtype, i) -> str:
  n = mujoco.mj_id2name(model, objtype, i)
  if n:
    return n
  kind = {J: "joint", B: "body", G: "geom", S: "site", A: "actuator"}[objtype]
  return f"{kind} {i}"


def _named(model, objtype, name, what) -> int:
  i = mujoco.mj_name2id(model, objtype, name)
  if i < 0:
    kind = {J: "joint", B: "body", G: "geom", S: "site"}[objtype]
    raise RobotError(f"{what} names {kind} '{name}', which is not in the model")
  return i


def _unique(taken: set, base: str) -> str:
  n, k = base, 1
  while n in taken:
    n, k = f"{base}_{k}", k + 1
  taken.add(n)
  return n


def _cap_solver(spec, name):
  """Caps the solver's iteration limits at the authored robots' (logged)."""
  opt = spec.option
  old = (int(opt.iterations), int(opt.ls_iterations))
  new = (min(old[0], _biped.SOLVER_ITERATIONS), min(old[1], _biped.SOLVER_LS_ITERATIONS))
  if new != old:
    opt.iterations, opt.ls_iterations = new
    _log.info("%s: solver iterations %d and line-search iterations %d capped at %d and %d", name,
              *old, *new)


def _check_timestep(model, name, strict):
  dt = float(model.opt.timestep)
  if math.isclose(dt, TIMESTEP, rel_tol=1e-9):
    return
  if strict:
    raise RobotError(f"{name}: timestep {dt:g} s differs from the controller's {TIMESTEP:g} s "
                     "(strict=True refuses to convert it)")
  how = ("finer, so the physics is at least as accurate" if dt > TIMESTEP else
         "coarser: check that the model stays stable")
  _log.warning("%s: timestep %g s converted to the controller's %g s (%s)", name, dt, TIMESTEP,
               how)


def _floating_base(model) -> int:
  free = [j for j in range(model.njnt) if model.jnt_type[j] == _FREE]
  if not free:
    raise RobotError("the model has no floating base: a biped needs a free joint on its base body")
  if len(free) > 1:
    raise RobotError(f"the model has {len(free)} free joints "
                     f"({', '.join(_nm(model, J, j) for j in free)}); a biped needs exactly one, "
                     "on its floating base")
  base = int(model.jnt_bodyid[free[0]])
  if model.body_parentid[base] != 0:
    raise RobotError(f"the free joint's body '{_nm(model, B, base)}' is not a child of the world")
  return base


def _reference_qpos(model) -> np.ndarray:
  if model.nkey:
    k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    return model.key_qpos[max(k, 0)].copy()
  return model.qpos0.copy()


def _yaw_matrix(R) -> np.ndarray:
  yaw = math.atan2(R[1, 0], R[0, 0])
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ancestors(model, b) -> list:
  """[b, parent(b), ..., world]."""
  out = [b]
  while b != 0:
    b = int(model.body_parentid[b])
    out.append(b)
  return out


def _welded(model, b) -> tuple:
  """b and the bodies fixed to it (its descendants reached without crossing a joint)."""
  out, stack = [], [b]
  while stack:
    x = stack.pop()
    out.append(x)
    stack.extend(c for c in range(1, model.nbody)
                 if model.body_parentid[c] == x and model.body_jntnum[c] == 0)
  return tuple(out)


def _support(model, data, g, d) -> float:
  """max over the points of geom g of d . p (world frame), or -inf for planes and the like."""
  t = int(model.geom_type[g])
  c, R, s = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), model.geom_size[g]
  u = R.T @ d  # d in the geom frame
  base = float(d @ c)
  if t == mujoco.mjtGeom.mjGEOM_SPHERE:
    return base + s[0]
  if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
    return base + s[1] * abs(u[2]) + s[0]
  if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
    return base + s[1] * abs(u[2]) + s[0] * math.hypot(u[0], u[1])
  if t == mujoco.mjtGeom.mjGEOM_BOX:
    return base + float(np.abs(u) @ s)
  if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
    return base + float(np.linalg.norm(s * u))
  if t == mujoco.mjtGeom.mjGEOM_MESH:
    m = model.geom_dataid[g]
    v = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]]
    return base + float(np.max(v @ u))
  return -math.inf


def _lowest(model, data, bodies) -> float:
  down = np.array([0.0, 0.0, -1.0])
  z = [-_support(model, data, g, down) for b in bodies for g in range(model.ngeom)
       if model.geom_bodyid[g] == b]
  z = [v for v in z if math.isfinite(v)]
  return min(z) if z else min(float(data.xpos[b, 2]) for b in bodies)


def _find_legs(model, data, base, leg_joints, foot_bodies) -> dict:
  R_base = data.xmat[base].reshape(3, 3)
  p_base = data.xpos[base]
  if foot_bodies is not None:
    _sides(foot_bodies, "foot_bodies")
    feet = {s: _named(model, B, foot_bodies[s], "foot_bodies") for s in SIDES}
  elif leg_joints is not None:
    _sides(leg_joints, "leg_joints")
    feet = {}
    for s in SIDES:
      if not leg_joints[s]:
        raise RobotError(f"leg_joints['{s}'] is empty")
      feet[s] = int(model.jnt_bodyid[_named(model, J, leg_joints[s][-1], "leg_joints")])
  else:
    feet = _find_feet(model, data, base, R_base, p_base)
  for s in SIDES:
    if base not in _ancestors(model, feet[s]) or feet[s] == base:
      raise RobotError(f"the {s} foot body '{_nm(model, B, feet[s])}' is not below the floating "
                       f"base '{_nm(model, B, base)}'")
  common = [b for b in _ancestors(model, feet["left"]) if b in _ancestors(model, feet["right"])][0]
  legs = {}
  for s in SIDES:
    if leg_joints is not None:
      joints = [_named(model, J, n, "leg_joints") for n in leg_joints[s]]
      chain = _ancestors(model, feet[s])  # foot first
      depth = []
      for j in joints:
        if int(model.jnt_bodyid[j]) not in chain:
          raise RobotError(f"leg_joints['{s}']: joint '{_nm(model, J, j)}' does not move the "
                           f"foot body '{_nm(model, B, feet[s])}'")
        depth.append(chain.index(int(model.jnt_bodyid[j])))
      if any(a < b for a, b in zip(depth, depth[1:])):
        raise RobotError(f"leg_joints['{s}'] are not in order from hip to ankle")
    else:
      bodies = _ancestors(model, feet[s])
      bodies = bodies[:bodies.index(common)][::-1]  # below the common ancestor, hip first
      joints = [j for b in bodies for j in range(model.body_jntadr[b],
                                                 model.body_jntadr[b] + model.body_jntnum[b])]
    for j in joints:
      if model.jnt_type[j] != _HINGE:
        raise RobotError(f"{s} leg joint '{_nm(model, J, j)}' is not a hinge")
    legs[s] = _classify(model, data, s, tuple(joints), feet[s], R_base)
  if len(legs["left"].joints) != len(legs["right"].joints):
    raise RobotError(f"the legs have {len(legs['left'].joints)} (left) and "
                     f"{len(legs['right'].joints)} (right) joints")
  y = {s: float(R_base[:, 1] @ (data.xpos[legs[s].foot] - p_base)) for s in SIDES}
  if not y["left"] > y["right"]:
    raise RobotError(f"the left foot '{_nm(model, B, legs['left'].foot)}' is not left of the "
                     f"right foot '{_nm(model, B, legs['right'].foot)}' in the base frame")
  return legs


def _sides(mapping, what):
  if set(mapping) != set(SIDES):
    raise RobotError(f"{what} must have exactly the sides {SIDES}, got {sorted(mapping)}")


def _find_feet(model, data, base, R_base, p_base) -> dict:
  """The two lowest bodies on different branches, one each side of the base."""
  below = [b for b in range(1, model.nbody) if b != base and base in _ancestors(model, b)]
  if not below:
    raise RobotError(f"cannot find the legs: the floating base '{_nm(model, B, base)}' has no "
                     "child bodies")
  low = {b: _lowest(model, data, _welded(model, b)) for b in below}
  side_y = {b: float(R_base[:, 1] @ (data.xpos[b] - p_base)) for b in below}
  order = sorted(below, key=lambda b: low[b])
  first = order[0]
  related = set(_ancestors(model, first))
  second = next((b for b in order[1:] if b not in related and first not in _ancestors(model, b)
                 and side_y[b] * side_y[first] < 0), None)
  if second is None:
    raise RobotError(f"cannot find the legs: no body on the other side of the base from the "
                     f"lowest body '{_nm(model, B, first)}' reaches down like a foot")
  feet = {}
  for b in (first, second):
    foot = next(a for a in _ancestors(model, b) if a == base or model.body_jntnum[a] > 0)
    feet["left" if side_y[b] > 0 else "right"] = foot
  return feet


def _classify(model, data, side, joints, foot, R_base) -> _Leg:
  def axis(j):
    return R_base.T @ data.xaxis[j]

  pitch = [j for j in joints if abs(axis(j)[1]) >= _AXIS_COS]
  if len(pitch) < 3:
    raise RobotError(f"cannot find the legs: the {side} chain to body '{_nm(model, B, foot)}' "
                     f"(joints {', '.join(_nm(model, J, j) for j in joints) or 'none'}) has no "
                     "knee; a leg needs hip pitch, knee and ankle pitch joints (axes within 30 "
                     "degrees of the base's y)")
  hip, ankle = pitch[0], pitch[-1]
  x = data.xanchor
  knee = max(pitch[1:-1], key=lambda j: min(np.linalg.norm(x[j] - x[hip]),
                                            np.linalg.norm(x[j] - x[ankle])))
  below = joints[joints.index(knee) + 1:]
  roll = ([j for j in below if abs(axis(j)[0]) >= _AXIS_COS] or [-1])[-1]
  return _Leg(side=side, joints=joints, foot=foot, foot_bodies=_welded(model, foot),
              hip_pitch=hip, knee=knee, ankle_pitch=ankle, ankle_roll=roll)


def _foot_geoms(model, leg: _Leg, colliding_only=False) -> list:
  geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in leg.foot_bodies
           and int(model.geom_type[g]) not in (int(mujoco.mjtGeom.mjGEOM_PLANE),
                                               int(mujoco.mjtGeom.mjGEOM_HFIELD))]
  hit = [g for g in geoms if model.geom_contype[g] or model.geom_conaffinity[g]]
  return hit if (hit or colliding_only) else geoms


def _sole_box(model, data, leg: _Leg, heading) -> tuple:
  """(lo, hi) (3,) bounding box of the foot's geoms in the sole frame, about the foot origin."""
  geoms = _foot_geoms(model, leg)
  if not geoms:
    raise RobotError(f"the {leg.side} foot body '{_nm(model, B, leg.foot)}' has no geoms to "
                     "take its sole from")
  o = data.xpos[leg.foot]
  lo, hi = np.zeros(3), np.zeros(3)
  for k in range(3):
    e = heading[:, k]
    hi[k] = max(_support(model, data, g, e) for g in geoms) - e @ o
    lo[k] = -max(_support(model, data, g, -e) for g in geoms) - e @ o
  return lo, hi


def _sole_centre(data, leg: _Leg, heading, lo, hi, joint_limit, weight, kind) -> tuple:
  """(x, y) of the sole site in the sole frame: the middle of the part of the sole under which
  the ankle can hold the robot's weight.

  The centre of pressure can sit a distance tau / (m g) from an ankle axis of torque limit tau:
  the sole's extent on that side of the axis, clipped to it, bounds the CoP the ankle can make.
  The planner rests the VRP on the sole site, so the middle of that range leaves the ankle as
  much torque forward as backward; with strong ankles it is the middle of the sole.
  """
  o = data.xpos[leg.foot]
  out = []
  for k, joint in ((0, leg.ankle_pitch), (1, leg.ankle_roll if kind == "flat" else -1)):
    if joint < 0:
      out.append(0.5 * (lo[k] + hi[k]))
      continue
    axis = float(heading[:, k] @ (data.xanchor[joint] - o))
    reach = joint_limit[joint] / weight
    a, b = max(lo[k], axis - reach), min(hi[k], axis + reach)
    out.append(0.5 * (a + b) if a <= b else float(np.clip(axis, lo[k], hi[k])))
  return tuple(out)


def _sole_points(lo, hi, kind, side) -> list:
  """Contact points (x, y) in the sole frame: toe then heel, for a flat foot outer side last."""
  yc = 0.5 * (lo[1] + hi[1])
  if kind == "line":
    return [(hi[0], yc), (lo[0], yc)]
  ys = (lo[1], hi[1]) if side == "left" else (hi[1], lo[1])
  return [(x, y) for x in (hi[0], lo[0]) for y in ys]


def _check_distinct_points(points, where, tol=1e-3):
  for i in range(len(points)):
    for k in range(i + 1, len(points)):
      if math.dist(points[i], points[k]) < tol:
        raise RobotError(f"{where}: sole points {i} and {k} coincide (within {tol * 1e3:g} mm); "
                         "the foot's geoms are too small to stand on")


def _name_unnamed(spec, elements, legs, torso):
  """Names the leg joints and the torso body that the metadata must name."""
  joints = elements["joints"]
  taken = {j.name for j in spec.joints}
  for s in SIDES:
    for k, j in enumerate(legs[s].joints):
      if not joints[j].name:
        joints[j].name = _unique(taken, f"{s}_leg_{k}")
  bodies = elements["bodies"]
  if not bodies[torso].name:
    bodies[torso].name = _unique({b.name for b in spec.bodies}, "torso")


# Actuators -----------------------------------------------------------------------------------
def _torque_limits(model, legs) -> dict:
  """{actuator id: torque limit (Nm)}; raises for anything that cannot become a joint motor."""
  out, by_joint = {}, {}
  for a in range(model.nu):
    what = f"actuator '{_nm(model, A, a)}'"
    t = int(model.actuator_trntype[a])
    if t != int(mujoco.mjtTrn.mjTRN_JOINT):
      raise RobotError(f"{what}: transmission {mujoco.mjtTrn(t).name[6:].lower()} is "
                       "not supported; only joint actuators can become torque motors")
    if int(model.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
      d = mujoco.mjtDyn(int(model.actuator_dyntype[a])).name[6:].lower()
      raise RobotError(f"{what}: dynamics {d} is not supported; "
                       "only motors and position or velocity servos become torque motors")
    gain, bias = int(model.actuator_gaintype[a]), int(model.actuator_biastype[a])
    if gain != int(mujoco.mjtGain.mjGAIN_FIXED) or bias not in (int(mujoco.mjtBias.mjBIAS_NONE),
                                                                int(mujoco.mjtBias.mjBIAS_AFFINE)):
      raise RobotError(f"{what}: gain/bias type is not a motor's or a position or velocity "
                       "servo's")
    j = int(model.actuator_trnid[a, 0])
    jn = _nm(model, J, j)
    if j in by_joint:
      raise RobotError(f"joint '{jn}' is driven by two actuators ('{_nm(model, A, by_joint[j])}' "
                       f"and '{_nm(model, A, a)}')")
    if int(model.jnt_type[j]) not in (_HINGE, int(mujoco.mjtJoint.mjJNT_SLIDE)):
      raise RobotError(f"{what} drives joint '{jn}', which is not a hinge or a slide")
    by_joint[j] = a
    gear = abs(float(model.actuator_gear[a, 0]))
    limits = []  # joint torques: the actuator's force is geared
    if model.jnt_actfrclimited[j]:
      limits.append(np.min(np.abs(model.jnt_actfrcrange[j])))
    if model.actuator_forcelimited[a]:
      limits.append(np.min(np.abs(model.actuator_forcerange[a])) * gear)
    if bias == int(mujoco.mjtBias.mjBIAS_NONE) and model.actuator_ctrllimited[a]:
      gain = abs(float(model.actuator_gainprm[a, 0]))
      limits.append(np.min(np.abs(model.actuator_ctrlrange[a])) * gain * gear)
    if not limits or not min(limits) > 0:
      raise RobotError(f"joint '{jn}' has no force limit: give it actuatorfrcrange (or its "
                       f"actuator '{_nm(model, A, a)}' a forcerange)")
    out[a] = float(min(limits))
  for s in SIDES:
    for j in legs[s].joints:
      if j not in by_joint:
        raise RobotError(f"{s} leg joint '{_nm(model, J, j)}' has no actuator")
  return out


def _motors(acts, limits):
  for a, lim in limits.items():
    act = acts[a]
    act.set_to_motor()
    act.inheritrange = 0
    act.gear = [1.0, 0, 0, 0, 0, 0]
    act.ctrlrange = [-lim, lim]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_FALSE


# Floor ---------------------------------------------------------------------------------------
def _floor_geoms(model) -> list:
  """The world's horizontal planes (normal +z)."""
  out = []
  for g in range(model.ngeom):
    if model.geom_bodyid[g] == 0 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
      R = np.zeros(9)
      mujoco.mju_quat2Mat(R, model.geom_quat[g])
      if R[8] > 1 - 1e-9:
        out.append(g)
  return out


def _floor(spec, geoms, model, terrain) -> str:
  """Turns every collision off and returns the floor geom's name (adding one if needed)."""
  for g in spec.geoms:
    g.contype, g.conaffinity = 0, 0
  floors = _floor_geoms(model)
  if terrain is not None:
    for g in floors:
      spec.delete(geoms[g])
    for g in spec.geoms:  # `_add_floor` names its geom "floor"
      if g.name == "floor":
        g.name = _unique({x.name for x in spec.geoms}, "floor")
    _biped._add_floor(spec, terrain, 1.0)
    return "floor"
  for g in floors:
    if abs(model.geom_pos[g, 2]) > 1e-9:
      raise RobotError(f"the floor plane '{_nm(model, G, g)}' is at z = {model.geom_pos[g, 2]:g}; "
                       "the controller needs it at z = 0")
  if floors:
    g = geoms[floors[0]]
    if not g.name:
      g.name = _unique({x.name for x in spec.geoms}, "floor")
    return g.name
  name = _unique({x.name for x in spec.geoms}, "floor")
  spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                          rgba=[0.45, 0.5, 0.55, 1], contype=0, conaffinity=0)
  return name


# Home pose -----------------------------------------------------------------------------------
def _home_pose(model, ref_qpos, base, legs, sole_ids, contact_ids, kind):
  """(home qpos (nq,), per side (straight hip-to-ankle length, ankle height above the sole))."""
  data = mujoco.MjData(model)
  q = ref_qpos.copy()
  fadr = model.jnt_qposadr[model.body_jntadr[base]]
  R_ref = np.zeros(9)
  mujoco.mju_quat2Mat(R_ref, q[fadr + 3:fadr + 7])
  R_ref = R_ref.reshape(3, 3)
  p_ref = q[fadr:fadr + 3].copy()
  for j in range(model.njnt):  # other joints: their reference angle, inside their range
    if model.jnt_type[j] == _HINGE and model.jnt_limited[j]:
      a = model.jnt_qposadr[j]
      q[a] = np.clip(q[a], *model.jnt_range[j])
  # Reference soles in the reference base frame: lateral offsets and forward position.
  data.qpos[:] = q
  mujoco.mj_kinematics(model, data)
  sole_ref = {s: R_ref.T @ (data.site_xpos[sole_ids[s]] - p_ref) for s in SIDES}
  q[fadr:fadr + 3] = [0.0, 0.0, p_ref[2]]
  q[fadr + 3:fadr + 7] = [1.0, 0.0, 0.0, 0.0]
  figures = {}
  for s in SIDES:
    knee_q, straight = _bend_knee(model, data, q, legs[s])
    q[model.jnt_qposadr[legs[s].knee]] = knee_q
    figures[s] = straight
  x_target = 0.5 * (sole_ref["left"][0] + sole_ref["right"][0])
  z_target = None
  for _ in range(6):  # move the feet under the CoM
    for s in SIDES:
      tgt = np.array([x_target, sole_ref[s][1], 0.0 if z_target is None else z_target])
      q = _solve_leg(model, data, q, legs[s], sole_ids[s], tgt + [0, 0, q[fadr + 2]],
                     z_free=z_target is None, line=kind == "line")
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    soles = {s: data.site_xpos[sole_ids[s]] - q[fadr:fadr + 3] for s in SIDES}
    z_target = 0.5 * (soles["left"][2] + soles["right"][2])
    com_x = data.subtree_com[base, 0] - q[fadr]
    x_target += com_x - 0.5 * (soles["left"][0] + soles["right"][0])
  data.qpos[:] = q
  mujoco.mj_kinematics(model, data)
  ids = [i for s in SIDES for i in contact_ids[s]]
  z = data.site_xpos[ids, 2]
  for s in SIDES:
    zs = data.site_xpos[contact_ids[s], 2]
    if np.ptp(zs) > 2e-3:
      raise RobotError(f"cannot level the {s} sole at home: its points differ by "
                       f"{1e3 * np.ptp(zs):.1f} mm in height (leg joints "
                       f"{', '.join(_nm(model, J, j) for j in legs[s].joints)})")
  q[fadr + 2] -= z.min() + _biped.HOME_PENETRATION
  centre = data.site_xpos[ids, :2].mean(axis=0)
  q[fadr:fadr + 2] -= centre
  lengths = {}
  for s in SIDES:
    ankle_h = float(data.xanchor[legs[s].ankle_pitch, 2] - data.site_xpos[sole_ids[s], 2])
    lengths[s] = (figures[s], ankle_h)
  return q, lengths


def _anchor_distance(model, data, q, leg) -> float:
  data.qpos[:] = q
  mujoco.mj_kinematics(model, data)
  return float(np.linalg.norm(data.xanchor[leg.hip_pitch] - data.xanchor[leg.ankle_pitch]))


def _bend_knee(model, data, q, leg):
  """(knee angle at `HOME_LEG_EXTENSION` of the straight hip-to-ankle distance, that distance)."""
  adr = model.jnt_qposadr[leg.knee]
  lo, hi = model.jnt_range[leg.knee] if model.jnt_limited[leg.knee] else (-math.pi, math.pi)
  grid = np.linspace(lo, hi, 721)
  qq = q.copy()
  dist = []
  for v in grid:
    qq[adr] = v
    dist.append(_anchor_distance(model, data, qq, leg))
  dist = np.array(dist)
  i = int(np.argmax(dist))
  straight = float(dist[i])
  target = HOME_LEG_EXTENSION * straight
  # Bend towards the side of the range with more room (a knee's range starts near straight).
  sides = [(grid[i:], dist[i:]), (grid[:i + 1][::-1], dist[:i + 1][::-1])]
  g, d = max(sides, key=lambda gd: abs(gd[0][-1] - gd[0][0]))
  below = np.flatnonzero(d <= target)
  if below.size == 0:
    return float(g[-1]), straight
  k = int(below[0])
  # Linear interpolation between the grid points around the target.
  t = (d[k - 1] - target) / max(d[k - 1] - d[k], 1e-12)
  return float(g[k - 1] + t * (g[k] - g[k - 1])), straight


def _solve_leg(model, data, q, leg, site, target, z_free, line, iterations=100):
  """Damped least squares on the leg's joints (knee fixed while `z_free`): the sole site at
  `target` (world; z ignored while `z_free`) and level, facing +x."""
  q = q.copy()
  joints = [j for j in leg.joints if not (z_free and j == leg.knee)]
  dofs = [model.jnt_dofadr[j] for j in joints]
  adrs = [model.jnt_qposadr[j] for j in joints]
  jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
  w_pos = np.array([1.0, 1.0, 0.0 if z_free else 1.0])
  for _ in range(iterations):
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    R = data.site_xmat[site].reshape(3, 3)
    e_pos = target - data.site_xpos[site]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.T.ravel())  # rotation from the sole to the level frame
    e_rot = np.zeros(3)
    mujoco.mju_quat2Vel(e_rot, quat, 1.0)  # its rotation vector, world frame
    # A line foot rolls freely about its own x axis: that rotation is weighed lightly.
    w_rot = np.eye(3) if not line else np.eye(3) - 0.9 * np.outer(R[:, 0], R[:, 0])
    mujoco.mj_jacSite(model, data, jacp, jacr, site)
    Jm = np.vstack([w_pos[:, None] * jacp[:, dofs], w_rot @ jacr[:, dofs]])
    e = np.concatenate([w_pos * e_pos, w_rot @ e_rot])
    if np.linalg.norm(e) < 1e-9:
      break
    dq = np.linalg.solve(Jm.T @ Jm + 1e-6 * np.eye(len(dofs)), Jm.T @ e)
    for a, j, v in zip(adrs, joints, dq):
      q[a] += v
      if model.jnt_limited[j]:
        q[a] = np.clip(q[a], *model.jnt_range[j])
  return q


def _gait(model, home, base, sole_ids, contact_ids, legs_figures, gait) -> GaitParams:
  if isinstance(gait, GaitParams):
    return gait
  data = mujoco.MjData(model)
  data.qpos[:] = home
  mujoco.mj_kinematics(model, data)
  mujoco.mj_comPos(model, data)
  ids = [i for s in SIDES for i in contact_ids[s]]
  com_height = float(data.subtree_com[base, 2] - data.site_xpos[ids, 2].min())
  leg_length = float(np.mean([sum(legs_figures[s]) for s in SIDES]))
  width = float(abs(data.site_xpos[sole_ids["left"], 1] - data.site_xpos[sole_ids["right"], 1]))
  gravity = float(np.linalg.norm(model.opt.gravity)) or 9.81
  derived = derive_gait(com_height, leg_length, width, gravity)
  if gait is None:
    return derived
  fields = {f.name for f in dataclasses.fields(GaitParams)}
  unknown = set(gait) - fields
  if unknown:
    raise RobotError(f"gait has unknown fields {sorted(unknown)}; known: {sorted(fields)}")
  return dataclasses.replace(derived, **dict(gait))
