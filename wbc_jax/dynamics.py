"""Dynamics quantities that the whole-body controller reads, as one small pytree.

The WBC (paper Sec. "Whole-body Robot Control") needs the joint-space dynamics

    M(q) qacc + h(q, qvel) = S^T tau + sum_c J_c^T f_c + qfrc_passive,

and, for every task, a Jacobian J and the drift term J̇q̇ such that a task's acceleration is
J qacc + J̇q̇. `Dynamics` bundles them. It is filled either on device from an `mjx.Model` /
`mjx.Data` (`from_mjx`, jit- and vmap-able) or on the host from a plain `mujoco.MjModel` /
`MjData` (`from_mujoco`, float64 numpy), so the same jitted controller runs inside thousands of
MJX envs and beside C MuJoCo for replay.

Randomized quantities are inputs: every number (masses, inertias, gravity, damping ...) is read
from the model passed at call time. `DynamicsSpec` holds integer ids only.

Conventions (both backends):
  * qpos (nq,) and qvel (nv,) are MuJoCo's: the free base has qpos[0:7] = (position, quaternion
    wxyz) and qvel[0:6] = (linear velocity in the world frame, angular velocity in the base
    frame).
  * Every Jacobian maps qvel to a world-frame velocity and has shape (..., 3, nv) (translational
    or rotational) or (..., 6, nv) (translational rows, then rotational rows).
  * J̇q̇ is d/dt(J) qvel at the current state, i.e. the task acceleration when qacc = 0 (the
    classical, not spatial, acceleration of a point).
  * Rotation matrices map body (site) coordinates to world coordinates.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from flax import struct
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

SIDES = ("left", "right")


@dataclasses.dataclass(frozen=True)
class DynamicsSpec:
  """Which sites and bodies `Dynamics` describes: integer ids only, hashable, never traced.

  It deliberately holds no model numbers (masses, lengths ...): those are read from the model
  handed to `from_mjx` / `from_mujoco`, which may be a randomized one.

  Attributes:
    contact_site_ids: per side (left, right), the contact site ids, n_c per side.
    foot_site_ids: (left, right) foot site ids.
    torso_body_id: the body whose orientation the WBC holds.
    root_body_id: the floating-base body (the body of the free joint). The CoM, its Jacobian
      and the total mass are those of this body's subtree, i.e. of the robot alone.
    actuator_dof_adr: dof address driven by each actuator, (nu,).
  """

  contact_site_ids: tuple[tuple[int, ...], tuple[int, ...]]
  foot_site_ids: tuple[int, int]
  torso_body_id: int
  root_body_id: int
  actuator_dof_adr: tuple[int, ...]

  @classmethod
  def from_robot(cls, robot: Any) -> "DynamicsSpec":
    """Builds the spec from a `robots.Robot`.

    Raises:
      ValueError: the model does not have exactly one free joint.
    """
    model = robot.mj_model
    free = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    if free.size != 1:
      raise ValueError(f"expected exactly one free joint (the floating base), got {free.size}")
    contact = np.asarray(robot.contact_site_ids)
    return cls(
        contact_site_ids=tuple(tuple(int(i) for i in row) for row in contact),
        foot_site_ids=tuple(int(robot.foot_site_ids[s]) for s in SIDES),
        torso_body_id=int(robot.torso_body_id),
        root_body_id=int(model.jnt_bodyid[free[0]]),
        actuator_dof_adr=tuple(int(i) for i in robot.actuator_dof_adr),
    )

  @property
  def n_contacts_per_foot(self) -> int:
    return len(self.contact_site_ids[0])


@struct.dataclass
class Dynamics:
  """Dynamics quantities at one state (add a leading batch axis under `vmap`).

  Shapes use nq, nv (model sizes) and n_c (contact points per foot); leading axis 2 is
  (left, right). All vectors are in the world frame unless said otherwise; SI units.

  Attributes:
    qpos: (nq,) joint positions (free base: position, quaternion wxyz).
    qvel: (nv,) joint velocities (free base: world linear, body-frame angular velocity).
    M: (nv, nv) joint-space inertia matrix, armature included.
    h: (nv,) bias force, Coriolis/centrifugal plus gravity (MuJoCo's `qfrc_bias`), so that
      M qacc + h = sum of applied generalized forces.
    qfrc_passive: (nv,) passive force (MuJoCo's `qfrc_passive`: joint damping -b qvel, joint
      springs, gravity compensation, fluid). It is *not* part of `h`; it acts alongside the
      actuator torques. Dry joint friction (`frictionloss`) is a constraint in MuJoCo and is in
      neither field.
    contact_pos: (2, n_c, 3) contact site positions (m).
    J_contact: (2, n_c, 3, nv) translational Jacobians of the contact sites.
    Jdot_qdot_contact: (2, n_c, 3) J̇q̇ of the contact sites (m/s^2).
    foot_pos: (2, 3) foot site positions (m).
    foot_rot: (2, 3, 3) foot site rotations (foot frame to world).
    J_foot: (2, 6, nv) foot site Jacobians, translational rows then rotational rows.
    Jdot_qdot_foot: (2, 6) J̇q̇ of the foot sites, linear then angular.
    com: (3,) robot centre of mass (m).
    com_vel: (3,) CoM velocity, J_com @ qvel (m/s).
    J_com: (3, nv) CoM Jacobian, sum_i m_i J_i / mass over the robot's bodies.
    Jdot_qdot_com: (3,) CoM J̇q̇ (m/s^2).
    mass: () total mass of the robot, from the model (kg).
    torso_rot: (3, 3) torso body rotation (body frame to world).
    torso_angvel: (3,) torso angular velocity, world frame (rad/s).
    J_torso_rot: (3, nv) rotational Jacobian of the torso (world frame).
    Jdot_qdot_torso: (3,) J̇q̇ of the torso angular velocity (rad/s^2).
    gravity: (3,) gravitational acceleration, from the model (m/s^2).
  """

  qpos: jax.Array
  qvel: jax.Array
  M: jax.Array
  h: jax.Array
  qfrc_passive: jax.Array
  contact_pos: jax.Array
  J_contact: jax.Array
  Jdot_qdot_contact: jax.Array
  foot_pos: jax.Array
  foot_rot: jax.Array
  J_foot: jax.Array
  Jdot_qdot_foot: jax.Array
  com: jax.Array
  com_vel: jax.Array
  J_com: jax.Array
  Jdot_qdot_com: jax.Array
  mass: jax.Array
  torso_rot: jax.Array
  torso_angvel: jax.Array
  J_torso_rot: jax.Array
  Jdot_qdot_torso: jax.Array
  gravity: jax.Array


# Model structure (kinematic tree) ------------------------------------------------------------
# The tree's integer structure is static in MJX (numpy fields of `mjx.Model`), so it is read
# from the model at trace time. No model *numbers* are read here.


def _subtree_bodies(model, root: int) -> np.ndarray:
  """Ids of `root` and all its descendants, (n,)."""
  parent = np.asarray(model.body_parentid)
  inside = np.zeros(model.nbody, dtype=bool)
  inside[root] = True
  for b in range(root + 1, model.nbody):  # MuJoCo orders parents before children.
    inside[b] = inside[parent[b]]
  return np.flatnonzero(inside)


def _chain_mask(model, body_ids: np.ndarray) -> np.ndarray:
  """(P, nv) bool: dof j moves body body_ids[p] (it sits on the body or one of its ancestors)."""
  parent = np.asarray(model.body_parentid)
  dof_body = np.asarray(model.dof_bodyid)
  mask = np.zeros((len(body_ids), model.nv), dtype=bool)
  for p, b in enumerate(body_ids):
    b = int(b)
    while b > 0:
      mask[p] |= dof_body == b
      b = int(parent[b])
  return mask


# MJX backend ---------------------------------------------------------------------------------


def forward_mjx(model: mjx.Model, data: mjx.Data) -> mjx.Data:
  """Runs the MJX stages `from_mjx` reads, at data.qpos / data.qvel.

  It is the smooth part of `mjx.forward` without collision, constraints and the solver:
  `mjx.kinematics`, `mjx.com_pos`, `mjx.crb` (M), `mjx.com_vel` (cvel, cdof_dot),
  `mjx.passive` (qfrc_passive) and `mjx.rne` (qfrc_bias). Call it on the state the controller
  acts on: after `mjx.step`, the data's derived fields belong to the state *before* the step.

  Args:
    model: the (possibly randomized) MJX model.
    data: MJX data with the wanted qpos (nq,) and qvel (nv,).

  Returns:
    `data` with xpos, xmat, xipos, site_xpos, site_xmat, subtree_com, cdof, cvel, cdof_dot,
    M, qfrc_passive and qfrc_bias updated.

  Raises:
    ValueError: the model has tendons (use `mjx.forward` then).
  """
  if model.ntendon:
    raise ValueError("forward_mjx does not handle tendons; run mjx.forward instead")
  data = mjx.kinematics(model, data)
  data = mjx.com_pos(model, data)
  data = mjx.crb(model, data)
  data = mjx.com_vel(model, data)
  data = mjx.passive(model, data)
  return mjx.rne(model, data)


def _point_jacobians(model: mjx.Model, data: mjx.Data, points: jax.Array,
                     body_ids: np.ndarray) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Jacobians and J̇q̇ of P world points, each fixed to a body.

  MuJoCo's motion dofs `cdof` (nv, 6) are spatial vectors [angular; linear] about the root
  subtree's CoM c, so the translational Jacobian of point p is cdof_lin + cdof_ang x (p - c).
  Differentiating with c held fixed in space (the instantaneous frame of `cdof_dot`) gives the
  exact, closed-form J̇q̇ (as in `mj_jacDot`); it costs O(P nv), no derivatives of the tree.

  Args:
    model: MJX model.
    data: MJX data after `forward_mjx` (or `mjx.forward`).
    points: (P, 3) world positions.
    body_ids: (P,) numpy ids of the bodies the points are fixed to.

  Returns:
    jacp: (P, 3, nv) translational Jacobians.
    jacr: (P, 3, nv) rotational Jacobians.
    jdp: (P, 3) translational J̇q̇.
    jdr: (P, 3) rotational J̇q̇.
  """
  body_ids = np.asarray(body_ids)
  mask = jnp.asarray(_chain_mask(model, body_ids), dtype=points.dtype)  # (P, nv)
  cdof_ang, cdof_lin = data.cdof[:, :3], data.cdof[:, 3:]
  offset = points - data.subtree_com[np.asarray(model.body_rootid)[body_ids]]  # (P, 3)
  jacp = cdof_lin[None] + jnp.cross(cdof_ang[None], offset[:, None, :])  # (P, nv, 3)
  jacp = jnp.swapaxes(jacp * mask[..., None], 1, 2)
  jacr = jnp.swapaxes(cdof_ang[None] * mask[..., None], 1, 2)

  # `mjx.com_vel` moves the axes of ball and free-rotation dofs with the parent's velocity,
  # while they are fixed in the child (`mj_jacDot` corrects this in J̇). Contracted with qvel the
  # correction is sum_j qvel_j (v_joint x cdof_j) = v_joint x v_joint = 0, so J̇q̇ needs none.
  cdof_dot = data.cdof_dot
  w = mask * data.qvel[None]  # (P, nv): the point's chain, weighted by qvel.
  pvel = w @ cdof_lin + jnp.cross(w @ cdof_ang, offset)  # (P, 3) point velocity
  jdr = w @ cdof_dot[:, :3]
  jdp = w @ cdof_dot[:, 3:] + jnp.cross(jdr, offset) + jnp.cross(w @ cdof_ang, pvel)
  return jacp, jacr, jdp, jdr


def from_mjx(model: mjx.Model, data: mjx.Data, spec: DynamicsSpec) -> Dynamics:
  """Fills `Dynamics` on device from MJX; jit- and vmap-able (over model and data).

  Args:
    model: the MJX model to use (nominal for the base policy, randomized for the oracle).
    data: MJX data whose kinematic and dynamic fields match its qpos/qvel: the output of
      `forward_mjx(model, data)` or `mjx.forward(model, data)`.
    spec: the ids (static).

  Returns:
    A `Dynamics` of jax arrays in the data's dtype, shapes as documented there.
  """
  n_c = spec.n_contacts_per_foot
  contact_ids = np.asarray(spec.contact_site_ids).reshape(-1)  # (2 n_c,)
  foot_ids = np.asarray(spec.foot_site_ids)
  site_body = np.asarray(model.site_bodyid)
  torso = spec.torso_body_id
  bodies = _subtree_bodies(model, spec.root_body_id)
  n_b = len(bodies)

  # One batched pass over all points: contacts, feet, torso origin, body CoMs.
  points = jnp.concatenate([data.site_xpos[contact_ids], data.site_xpos[foot_ids],
                            data.xpos[torso][None], data.xipos[bodies]])
  point_bodies = np.concatenate([site_body[contact_ids], site_body[foot_ids], [torso], bodies])
  jacp, jacr, jdp, jdr = _point_jacobians(model, data, points, point_bodies)
  n_s = len(contact_ids)
  f, t = slice(n_s, n_s + 2), n_s + 2
  b = slice(n_s + 3, n_s + 3 + n_b)

  body_mass = model.body_mass[bodies]
  mass = jnp.sum(body_mass)
  weight = body_mass / mass
  J_com = jnp.einsum("b,bin->in", weight, jacp[b])
  return Dynamics(
      qpos=data.qpos,
      qvel=data.qvel,
      M=mjx.full_m(model, data),
      h=data.qfrc_bias,
      qfrc_passive=data.qfrc_passive,
      contact_pos=points[:n_s].reshape(2, n_c, 3),
      J_contact=jacp[:n_s].reshape(2, n_c, 3, model.nv),
      Jdot_qdot_contact=jdp[:n_s].reshape(2, n_c, 3),
      foot_pos=points[f],
      foot_rot=data.site_xmat[foot_ids].reshape(2, 3, 3),
      J_foot=jnp.concatenate([jacp[f], jacr[f]], axis=1),
      Jdot_qdot_foot=jnp.concatenate([jdp[f], jdr[f]], axis=1),
      com=weight @ points[b],
      com_vel=J_com @ data.qvel,
      J_com=J_com,
      Jdot_qdot_com=weight @ jdp[b],
      mass=mass,
      torso_rot=data.xmat[torso].reshape(3, 3),
      torso_angvel=jacr[t] @ data.qvel,
      J_torso_rot=jacr[t],
      Jdot_qdot_torso=jdr[t],
      gravity=model.opt.gravity,
  )


# Plain MuJoCo backend ------------------------------------------------------------------------


def forward_mujoco(model: mujoco.MjModel, data: mujoco.MjData) -> None:
  """Computes, in place, what `from_mujoco` reads: `mj_fwdPosition` then `mj_fwdVelocity`.

  `mujoco.mj_forward` does the same and more. As with MJX, after `mj_step` the data's derived
  fields belong to the state before the step, so call one of them first.
  """
  mujoco.mj_fwdPosition(model, data)
  mujoco.mj_fwdVelocity(model, data)


def _mujoco_jdot_qdot(model, data, point, body) -> tuple[np.ndarray, np.ndarray]:
  """J̇q̇ of a world point fixed to `body`, from `mj_jacDot`: (linear (3,), angular (3,))."""
  jdp, jdr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
  mujoco.mj_jacDot(model, data, jdp, jdr, point, body)
  return jdp @ data.qvel, jdr @ data.qvel


def from_mujoco(model: mujoco.MjModel, data: mujoco.MjData, spec: DynamicsSpec) -> Dynamics:
  """Fills `Dynamics` on the host from plain MuJoCo, in float64 numpy.

  Uses MuJoCo's own routines (`mj_fullM`, `mj_jacSite`, `mj_jacBody`, `mj_jacBodyCom`,
  `mj_jacDot`, `qfrc_bias`), independent of the MJX path, so the two can check each other. The
  result can be fed to the same jitted JAX controller as `from_mjx`'s.

  Args:
    model: the MuJoCo model to use (nominal or randomized).
    data: MuJoCo data after `forward_mujoco(model, data)` or `mujoco.mj_forward(model, data)`.
    spec: the ids.

  Returns:
    A `Dynamics` of float64 numpy arrays (copies), shapes as documented there.
  """
  nv = model.nv
  qvel = data.qvel.copy()
  M = np.zeros((nv, nv))
  mujoco.mj_fullM(model, data, M)

  def site(s):
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, s)
    return (jacp, jacr) + _mujoco_jdot_qdot(model, data, data.site_xpos[s], model.site_bodyid[s])

  contacts = [[site(s) for s in row] for row in spec.contact_site_ids]
  feet = [site(s) for s in spec.foot_site_ids]

  bodies = _subtree_bodies(model, spec.root_body_id)
  body_mass = model.body_mass[bodies]
  mass = float(np.sum(body_mass))
  J_com, jd_com = np.zeros((3, nv)), np.zeros(3)
  for b, m_b in zip(bodies, body_mass):
    jacp = np.zeros((3, nv))
    mujoco.mj_jacBodyCom(model, data, jacp, None, b)
    J_com += m_b / mass * jacp
    jd_com += m_b / mass * _mujoco_jdot_qdot(model, data, data.xipos[b], b)[0]

  torso = spec.torso_body_id
  J_torso = np.zeros((3, nv))
  mujoco.mj_jacBody(model, data, None, J_torso, torso)
  jd_torso = _mujoco_jdot_qdot(model, data, data.xpos[torso], torso)[1]

  return Dynamics(
      qpos=data.qpos.copy(),
      qvel=qvel,
      M=M,
      h=data.qfrc_bias.copy(),
      qfrc_passive=data.qfrc_passive.copy(),
      contact_pos=data.site_xpos[np.asarray(spec.contact_site_ids)].copy(),
      J_contact=np.array([[c[0] for c in row] for row in contacts]),
      Jdot_qdot_contact=np.array([[c[2] for c in row] for row in contacts]),
      foot_pos=data.site_xpos[list(spec.foot_site_ids)].copy(),
      foot_rot=data.site_xmat[list(spec.foot_site_ids)].reshape(2, 3, 3).copy(),
      J_foot=np.array([np.concatenate([f[0], f[1]]) for f in feet]),
      Jdot_qdot_foot=np.array([np.concatenate([f[2], f[3]]) for f in feet]),
      com=body_mass @ data.xipos[bodies] / mass,
      com_vel=J_com @ qvel,
      J_com=J_com,
      Jdot_qdot_com=jd_com,
      mass=np.float64(mass),
      torso_rot=data.xmat[torso].reshape(3, 3).copy(),
      torso_angvel=J_torso @ qvel,
      J_torso_rot=J_torso,
      Jdot_qdot_torso=jd_torso,
      gravity=model.opt.gravity.copy(),
  )

