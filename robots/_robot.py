"""Robot description: a MuJoCo model plus the metadata that the planner, WBC and env read.

Nothing downstream hard-codes a joint, site or body name: it reads them from a `Robot`.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Mapping, Sequence

import mujoco
import numpy as np

SIDES = ("left", "right")
TIMESTEP = 0.001  # s: the physics step the controller and the env run at (5 per control tick)


class RobotError(ValueError):
  """Raised for an unknown robot or metadata that does not match its model."""


@dataclasses.dataclass(frozen=True)
class GaitParams:
  """Default walking parameters of a robot (SI units).

  Attributes:
    step_duration: duration of one step, single plus double support (s).
    double_support_fraction: share of `step_duration` spent in double support.
    stance_width: lateral distance between the two feet's centres (m).
    swing_height: apex height of the swing foot above its lift-off/touch-down line (m).
    max_command: (vx, vy, wz) absolute limits of the velocity command (m/s, m/s, rad/s).
    min_vx: lowest (most backward) forward velocity command (m/s), <= 0.
  """

  step_duration: float
  double_support_fraction: float
  stance_width: float
  swing_height: float
  max_command: tuple[float, float, float]
  min_vx: float

  @property
  def single_support_duration(self) -> float:
    return self.step_duration * (1.0 - self.double_support_fraction)

  @property
  def double_support_duration(self) -> float:
    return self.step_duration * self.double_support_fraction


@dataclasses.dataclass(frozen=True)
class RobotMetadata:
  """Names and figures of a biped, checked against its model at load time.

  Attributes:
    leg_joints: per side ("left", "right"), the leg joint names from hip to ankle.
    foot_sites: per side, a site at the sole centre, x forward, z up (the foot frame).
    contact_sites: per side, sites at the foot's contact points on the sole (4 for a flat
      foot, 2 for a line foot), in a fixed order.
    contact_geoms: per side, the geoms that touch the floor, one per contact site.
    torso_body: the body whose orientation the WBC holds upright.
    torso_site: a site on the torso (for its pose).
    imu_site: the IMU site.
    foot_type: "flat" or "line".
    gait: default gait parameters.
    arm_joints: arm joint names (empty when arms are lumped into the torso).
    home_key: name of the standing keyframe.
  """

  leg_joints: Mapping[str, Sequence[str]]
  foot_sites: Mapping[str, str]
  contact_sites: Mapping[str, Sequence[str]]
  contact_geoms: Mapping[str, Sequence[str]]
  torso_body: str
  torso_site: str
  imu_site: str
  foot_type: str
  gait: GaitParams
  arm_joints: Sequence[str] = ()
  home_key: str = "home"

  @classmethod
  def from_dict(cls, d: Mapping) -> "RobotMetadata":
    d = dict(d)
    try:
      d["gait"] = GaitParams(**d["gait"])
    except (KeyError, TypeError) as e:
      raise RobotError(f"metadata 'gait' is missing or malformed: {e}") from e
    try:
      return cls(**d)
    except TypeError as e:
      raise RobotError(f"malformed robot metadata: {e}") from e


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
  """A biped: its MuJoCo model (with the floor) and the metadata the controllers need.

  All ids and arrays below are derived from `mj_model` and `metadata` at load time.

  Attributes:
    name: robot name.
    mj_model: compiled `mujoco.MjModel`, floor included, timestep 1 ms.
    metadata: the names and gait figures.
    leg_qpos_adr / leg_dof_adr: per side, qpos / dof addresses of the leg joints, shape (n_leg,).
    actuator_dof_adr: dof address driven by each actuator, shape (nu,).
    torque_limits: per-actuator torque limit (Nm), shape (nu,).
    foot_site_ids: per side, the foot site id.
    contact_site_ids: (2, n_contact) site ids, row 0 left, row 1 right.
    foot_polygon: (n_contact, 2) contact point (x, y) in the foot frame (identical for both feet).
    torso_body_id, torso_site_id, imu_site_id: ids.
    home_qpos: (nq,) standing configuration.
    com_height: nominal CoM height above the soles at `home_qpos` (m).
    total_mass: sum of body masses (kg).
  """

  name: str
  mj_model: mujoco.MjModel
  metadata: RobotMetadata
  leg_qpos_adr: dict
  leg_dof_adr: dict
  actuator_dof_adr: np.ndarray
  torque_limits: np.ndarray
  foot_site_ids: dict
  contact_site_ids: np.ndarray
  foot_polygon: np.ndarray
  torso_body_id: int
  torso_site_id: int
  imu_site_id: int
  home_qpos: np.ndarray
  com_height: float
  total_mass: float

  # Convenience views ------------------------------------------------------------------
  @property
  def gait(self) -> GaitParams:
    return self.metadata.gait

  @property
  def foot_type(self) -> str:
    return self.metadata.foot_type

  @property
  def dof_per_leg(self) -> int:
    return len(self.metadata.leg_joints["left"])

  @property
  def n_contacts_per_foot(self) -> int:
    return self.contact_site_ids.shape[1]

  @property
  def nq(self) -> int:
    return self.mj_model.nq

  @property
  def nv(self) -> int:
    return self.mj_model.nv

  @property
  def nu(self) -> int:
    return self.mj_model.nu

  def standing_height(self) -> float:
    """Height (m) of the robot standing straight (all joints 0), sole to top of geometry."""
    return _standing_height(self.mj_model, self.contact_site_ids)

  def summary(self) -> dict:
    """Figures computed from the model itself (not stored numbers)."""
    return {
        "name": self.name,
        "mass_kg": round(self.total_mass, 3),
        "height_m": round(self.standing_height(), 4),
        "dof_per_leg": self.dof_per_leg,
        "foot": self.foot_type,
        "nq": self.nq,
        "nv": self.nv,
        "nu": self.nu,
        "contact_points_per_foot": self.n_contacts_per_foot,
        "com_height_m": round(self.com_height, 4),
        "torque_limits_nm": [float(x) for x in self.torque_limits],
        "gait": dataclasses.asdict(self.gait),
    }

  def summary_json(self) -> str:
    return json.dumps(self.summary(), indent=2)


def _standing_height(model: mujoco.MjModel, contact_site_ids: np.ndarray) -> float:
  data = mujoco.MjData(model)
  data.qpos[:] = model.qpos0
  mujoco.mj_forward(model, data)
  sole_z = float(np.min(data.site_xpos[contact_site_ids.ravel(), 2]))
  top = -np.inf
  for g in range(model.ngeom):
    if model.geom_bodyid[g] == 0:  # floor and other world geoms
      continue
    # Bounding sphere top is loose for long geoms; use the oriented box extent instead.
    top = max(top, _geom_top(model, data, g))
  return float(top - sole_z)


def _geom_top(model, data, g) -> float:
  size = model.geom_size[g]
  t = model.geom_type[g]
  rot = data.geom_xmat[g].reshape(3, 3)
  center = data.geom_xpos[g]
  if t == mujoco.mjtGeom.mjGEOM_SPHERE:
    return center[2] + size[0]
  if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
    return center[2] + abs(rot[2, 2]) * size[1] + size[0]
  if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
    return center[2] + abs(rot[2, 2]) * size[1] + np.hypot(rot[2, 0], rot[2, 1]) * size[0]
  if t == mujoco.mjtGeom.mjGEOM_BOX:
    return center[2] + float(np.abs(rot[2, :]) @ size)
  if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
    return center[2] + float(np.sqrt((rot[2, :] ** 2) @ size**2))
  # Meshes and others: the bounding sphere.
  return center[2] + model.geom_rbound[g]


def _id(model, objtype, name, what):
  i = mujoco.mj_name2id(model, objtype, name)
  if i < 0:
    raise RobotError(f"metadata names {what} '{name}', which is not in the model")
  return i


def build_robot(name: str, model: mujoco.MjModel, metadata: RobotMetadata) -> Robot:
  """Checks `metadata` against `model` and derives ids, addresses and figures.

  Raises:
    RobotError: a named joint, site or body is missing, or the metadata is inconsistent.
  """
  md = metadata
  J, S, B, G = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY,
                mujoco.mjtObj.mjOBJ_GEOM)
  if md.foot_type not in ("flat", "line"):
    raise RobotError(f"foot_type must be 'flat' or 'line', got {md.foot_type!r}")
  for key in ("leg_joints", "foot_sites", "contact_sites", "contact_geoms"):
    if set(getattr(md, key)) != set(SIDES):
      raise RobotError(f"metadata '{key}' must have exactly the sides {SIDES}")
  leg_qpos, leg_dof = {}, {}
  for side in SIDES:
    ids = [_id(model, J, j, "joint") for j in md.leg_joints[side]]
    leg_qpos[side] = np.array([model.jnt_qposadr[i] for i in ids])
    leg_dof[side] = np.array([model.jnt_dofadr[i] for i in ids])
  if len(md.leg_joints["left"]) != len(md.leg_joints["right"]):
    raise RobotError("left and right legs have different joint counts")
  for j in md.arm_joints:
    _id(model, J, j, "joint")
  foot_ids = {s: _id(model, S, md.foot_sites[s], "site") for s in SIDES}
  contact_ids = np.array([[_id(model, S, c, "site") for c in md.contact_sites[s]] for s in SIDES])
  for s in SIDES:
    for g in md.contact_geoms[s]:
      _id(model, G, g, "geom")
    if len(md.contact_geoms[s]) != len(md.contact_sites[s]):
      raise RobotError(f"{s}: contact_geoms and contact_sites differ in length")
    if len(set(md.contact_geoms[s])) != len(md.contact_geoms[s]):
      dup = next(g for g in md.contact_geoms[s] if list(md.contact_geoms[s]).count(g) > 1)
      raise RobotError(f"{s} foot: contact geom '{dup}' is named for two contact points")
    if len(set(md.contact_sites[s])) != len(md.contact_sites[s]):
      dup = next(c for c in md.contact_sites[s] if list(md.contact_sites[s]).count(c) > 1)
      raise RobotError(f"{s} foot: contact site '{dup}' is named for two contact points")
  if not np.isclose(model.opt.timestep, TIMESTEP, rtol=1e-9, atol=0):
    raise RobotError(f"timestep {model.opt.timestep:g} s: the controller runs physics at "
                     f"{TIMESTEP:g} s (robots.import_mjcf converts it)")
  n_expected = 4 if md.foot_type == "flat" else 2
  if contact_ids.shape[1] != n_expected:
    raise RobotError(f"a {md.foot_type} foot needs {n_expected} contact points, "
                     f"got {contact_ids.shape[1]}")
  torso_body = _id(model, B, md.torso_body, "body")
  torso_site = _id(model, S, md.torso_site, "site")
  imu_site = _id(model, S, md.imu_site, "site")
  key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, md.home_key)
  if key < 0:
    raise RobotError(f"metadata names keyframe '{md.home_key}', which is not in the model")
  g = md.gait
  if not (g.step_duration > 0 and 0 < g.double_support_fraction < 1 and g.stance_width > 0
          and g.swing_height > 0):
    raise RobotError(f"gait parameters out of range: {g}")

  act_dof = []
  for a in range(model.nu):
    if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
      raise RobotError(f"actuator {a} is not a joint actuator")
    act_dof.append(model.jnt_dofadr[model.actuator_trnid[a, 0]])
  act_dof = np.array(act_dof, dtype=np.int32)
  limits = np.abs(model.actuator_ctrlrange[:, 1]) * np.abs(model.actuator_gear[:, 0])

  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, key)
  mujoco.mj_forward(model, data)
  home_qpos = data.qpos.copy()
  for s, row in zip(SIDES, contact_ids):
    p = data.site_xpos[row]
    for i in range(len(row)):
      for k in range(i + 1, len(row)):
        if np.linalg.norm(p[i] - p[k]) < 1e-3:
          raise RobotError(f"{s} foot: contact sites '{md.contact_sites[s][i]}' and "
                           f"'{md.contact_sites[s][k]}' coincide (within 1 mm)")
  sole_z = float(np.min(data.site_xpos[contact_ids.ravel(), 2]))
  com_height = float(data.subtree_com[0, 2] - sole_z)
  # Foot polygon in the foot frame, from the left foot.
  R = data.site_xmat[foot_ids["left"]].reshape(3, 3)
  p = data.site_xpos[foot_ids["left"]]
  poly = ((data.site_xpos[contact_ids[0]] - p) @ R)[:, :2]
  return Robot(
      name=name, mj_model=model, metadata=md, leg_qpos_adr=leg_qpos, leg_dof_adr=leg_dof,
      actuator_dof_adr=act_dof, torque_limits=limits, foot_site_ids=foot_ids,
      contact_site_ids=contact_ids, foot_polygon=poly, torso_body_id=torso_body,
      torso_site_id=torso_site, imu_site_id=imu_site, home_qpos=home_qpos,
      com_height=com_height, total_mass=float(np.sum(model.body_mass)))
