"""The inverse-dynamics whole-body controller: (dynamics, references, gains) -> (torques, diagnostics).

One code path serves the base policy (nominal model, noisy state) and the oracle (true model and
state): the caller decides which `Dynamics` it passes. Nothing here is cached from a model.

Tasks (paper, "Whole-body Robot Control"; Englsberger et al. 2018):

* CoM: the DCM tracking law, eq. (4),  v = v_ref + (I + b K_ξ)(ξ − ξ_ref), gives the VRP to
  command; eq. (5), F = m/b² (x − v), is the total force on the CoM, so the CoM task asks for
  ẍ = F/m:  J_com q̈ + J̇_com q̇ = (x − v)/b².
* Swing foot: J_foot q̈ + J̇q̇ = a_ref + K_p (p_ref − p) + K_d (ṗ_ref − ṗ) (position and yaw).
* Stance foot: J_foot q̈ + J̇q̇ = −K_d,stance ṗ (held, drift damped).
* Torso orientation: upright with the feet's mean yaw, PD on the rotation error.
* Posture: joint PD towards the home posture, with a small weight (arms, if modelled, too).
* Regularization of q̈ and of the contact forces.

Contact forces (`WBCConfig.contact_model`): "points" has one 3D force per contact point, each in
a linearized friction cone (the QP of the paper's controller: 18 + 24 = 42 variables for a biped
with 12 leg joints and four-point feet); "wrench" has one 6D wrench per foot at the centre of its
support rectangle, in the sole frame, inside the contact wrench cone of the same corner pyramids
(`qp.contact_wrench_cone`): the same set of feasible contact wrenches, with 12 force variables
instead of 24 (30 in all), which a QP solver pays for cubically.

A solve whose result is non-finite, violates its constraints or is far from complementary is
replaced by a joint PD with gravity compensation; the event and its reasons (`REJECTION_REASONS`,
`rejection`) are flagged in the diagnostics, and no NaN is emitted.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mjx_dcm
from wbc_jax import dense_ip
from wbc_jax import qp as qplib

GRAVITY = 9.81
CONTACT_MODELS = ("points", "wrench")
# Why a QP result is rejected, in the order of `Diagnostics.rejected` (`rejection`).
REJECTION_REASONS = ("nonfinite", "equality", "inequality", "complementarity")


@dataclasses.dataclass(frozen=True)
class WBCConfig:
  """Gains and weights (hashable, so it can be a static argument of `jit`).

  Gains are given as natural frequencies ω (rad/s) and damping ratios, so that one set of defaults
  serves robots of 5 kg and of 70 kg: K_p = ω², K_d = 2 ζ ω.
  """

  com_height: float  # Δz of the DCM (m); b = sqrt(Δz / g)
  q_home: tuple  # (nu,) actuated joint positions of the home posture (posture task, fallback)
  actuated_dofs: tuple  # (nu,) dof addresses of the actuators
  actuated_qpos: tuple  # (nu,) qpos addresses of the actuated joints
  torque_limits: tuple  # (nu,) Nm
  n_contacts_per_foot: int
  line_foot: bool = False  # the foot touches along its x axis and may roll freely about it
  contact_model: str = "points"  # "points" (3D force per point) or "wrench" (6D per foot);
  # `for_robot` picks "wrench" for flat (four-point) feet and "points" for line feet
  k_xi: float = 5.0  # K_ξ (1/s), DCM error decays as exp(−K_ξ t)
  foot_omega: float = 40.0
  foot_rot_omega: float = 30.0
  stance_damping: float = 20.0  # 1/s, on the stance foot's velocity
  torso_omega: float = 25.0
  posture_omega: float = 8.0
  zeta: float = 1.0
  w_com: float = 10.0
  w_swing: float = 1.0
  w_swing_rot: float = 0.3
  w_stance: float = 30.0
  w_torso: float = 0.5
  w_posture: float = 0.01
  w_qacc: float = 1e-5
  w_force: float = 1e-2
  w_torque: float = 1e-2  # on τ/τ_max: makes the torques (not just the cost) well determined
  mu: float = 1.0  # nominal friction coefficient (the caller may pass the model's)
  f_min: float = 0.01  # per stance contact point, as a share of the robot's weight
  f_max: float = 1.5  # per stance contact point, as a share of the robot's weight
  iterations: int = 20  # fixed interior point budget (see `wbc_jax.qp.solve`); `for_robot`
  # picks `default_iterations`
  qp_solver: str = "auto"  # "auto", "qpax", "dense" or "pallas" (see `wbc_jax.qp.solve`)
  eq_tol: float = 1e-3  # accepted equality residual (share of the weight)
  ineq_tol: float = 1e-2  # accepted constraint violation (share of weight / of torque limit)
  gap_tol: float = 1e-2  # accepted complementarity mean(s ∘ z) / max diag Q (`qp.Solution.gap`)
  fallback_omega: float = 15.0

  @classmethod
  def for_robot(cls, robot, **overrides) -> "WBCConfig":
    """Defaults for a `robots.Robot` (same code path for all robots; no per-robot tuning here)."""
    m = robot.mj_model
    qadr = [int(m.jnt_qposadr[m.actuator_trnid[a, 0]]) for a in range(m.nu)]
    kw = dict(
        com_height=float(robot.com_height),
        q_home=tuple(float(robot.home_qpos[i]) for i in qadr),
        actuated_dofs=tuple(int(i) for i in robot.actuator_dof_adr),
        actuated_qpos=tuple(qadr),
        torque_limits=tuple(float(t) for t in robot.torque_limits),
        n_contacts_per_foot=int(robot.n_contacts_per_foot),
        line_foot=robot.foot_type == "line",
        # The wrench model has the same feasible contact wrenches as four corner pyramids with
        # half the force variables (30 instead of 42); a line foot has two points and gains nothing.
        contact_model="points" if robot.foot_type == "line" else "wrench",
        mu=float(m.pair_friction[0, 0]) if m.npair else 1.0,
    )
    kw.update(overrides)
    if "iterations" not in overrides:
      kw["iterations"] = default_iterations(kw["contact_model"], kw["line_foot"])
    cfg = cls(**kw)
    if not cfg.com_height > 0:
      raise ValueError(f"com_height must be positive, got {cfg.com_height}")
    if cfg.iterations < 1:
      raise ValueError(f"iterations must be >= 1, got {cfg.iterations}")
    if cfg.contact_model not in CONTACT_MODELS:
      raise ValueError(f"contact_model must be one of {CONTACT_MODELS}, got {cfg.contact_model!r}")
    if cfg.qp_solver not in qplib.SOLVERS:
      raise ValueError(f"qp_solver must be one of {qplib.SOLVERS}, got {cfg.qp_solver!r}")
    return cfg

  @property
  def b(self) -> float:
    return float(np.sqrt(self.com_height / GRAVITY))


def default_iterations(contact_model: str, line_foot: bool) -> int:
  """The interior point budget `WBCConfig.for_robot` picks (float32, 3e-5 slack floor).

  14 for "wrench" (flat feet) and 18 for "points" on line feet: within 1e-3 of float64 on 1,000
  walking states with margin (max 3.5e-5 / 7.8e-5 and 2.7e-5 on the H100), and, for the line
  feet, fewer float32 outliers on perturbed one-foot QPs than 16 or 20 (docs/results.md,
  "Iteration budget"). 20 for "points" on flat feet, where no smaller budget was checked.
  """
  if contact_model == "wrench":
    return 14
  return 18 if line_foot else 20


# The float gains, weights and tolerances of `WBCConfig` that a user may tune (everything except
# the robot's geometry, which `for_robot` reads from the model): what `EnvConfig.wbc_overrides`
# accepts.
TUNABLE_FIELDS = tuple(f.name for f in dataclasses.fields(WBCConfig)
                       if f.type in (float, "float") and f.name != "com_height")


class TaskReferences(NamedTuple):
  """What the WBC tracks, per control step (world frame). Side order: left, right.

  Attributes:
    dcm: (3,) ξ_ref.
    vrp: (3,) v_ref.
    foot_pos: (2, 3) foot (sole centre) position reference.
    foot_vel: (2, 3), foot_acc: (2, 3).
    foot_yaw: (2,) foot yaw reference (rad), foot_yaw_rate: (2,).
    stance: (2,) 1.0 where the foot carries load (stance), 0.0 in swing.
  """

  dcm: jax.Array
  vrp: jax.Array
  foot_pos: jax.Array
  foot_vel: jax.Array
  foot_acc: jax.Array
  foot_yaw: jax.Array
  foot_yaw_rate: jax.Array
  stance: jax.Array


class Diagnostics(NamedTuple):
  dcm_error: jax.Array  # () ‖ξ − ξ_ref‖ (m)
  foot_error: jax.Array  # (2,) ‖p − p_ref‖ per foot (m)
  vrp_command: jax.Array  # (3,) v of eq. (4)
  com_acc_des: jax.Array  # (3,) F/m of eq. (5)
  contact_forces: jax.Array  # (2, n_c, 3) N
  qacc: jax.Array  # (nv,)
  eq_residual: jax.Array  # () relative
  ineq_violation: jax.Array  # () relative
  fallback: jax.Array  # () bool: the QP result was rejected
  saturation: jax.Array  # () share of joints at their torque limit
  gap: jax.Array  # () complementarity of the solve (`qp.Solution.gap`)
  rejected: jax.Array  # (4,) bool: why it was rejected, per `REJECTION_REASONS`


def rotz(yaw):
  """Rotation matrix (3, 3) of `yaw` (rad) about the world z axis."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  z, o = jnp.zeros_like(yaw), jnp.ones_like(yaw)
  return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def rotation_error(R_des, R):
  """World-frame rotation error vee(½(R_d Rᵀ − R R_dᵀ)); ≈ the rotation vector for small errors."""
  E = R_des @ R.T
  S = 0.5 * (E - E.T)
  return jnp.stack([S[2, 1], S[0, 2], S[1, 0]])


class _DCMGains(NamedTuple):
  """The fields of `mjx_dcm.PlannerConfig` that `mjx_dcm.dcm_control` reads (unit mass)."""

  b: float
  k_xi: float
  mass: float = 1.0


class _DCMReferences(NamedTuple):
  """ξ_ref and v_ref, the two reference fields `mjx_dcm.dcm_control` reads."""

  dcm: jax.Array
  vrp: jax.Array


def dcm_law(com, com_vel, dcm_ref, vrp_ref, b, k_xi):
  """Eqs. (1), (4), (5): measured DCM, commanded VRP, and the CoM acceleration F/m.

  ξ = x + b ẋ (eq. 1); the law itself is the planner package's `mjx_dcm.dcm_control`
  (eqs. 4-5), evaluated at unit mass so that its force is the acceleration.
  """
  xi = com + b * com_vel  # eq. (1)
  v, acc = mjx_dcm.dcm_control(_DCMReferences(dcm_ref, vrp_ref), xi, com, _DCMGains(b, k_xi))
  return xi, v, acc


def contact_map(dyn, cfg: WBCConfig):
  """The contact force variables' map to generalized forces, and the feet's support geometry.

  Returns a dict with
    JT: (nv, n_f) generalized force of the force variables (n_f = 3 n_c for "points", 12 for
      "wrench": per foot, (f, τ / L) in the sole frame at the support centre),
    and, for "wrench" only,
    offsets: (2, n_c, 3) the contact points about the support centre, in the sole frame,
    half_x, half_y: (2,) support half-lengths X, Y,
    torque_scale: (2,) L = max(X, Y): the torque variables are τ / L, of the forces' size, so that
      the force regularization weighs them as it weighs corner forces.

  The wrench rows are exact for rigid feet: the centre c = mean of the contact points has
  J_c = mean of their Jacobians, and a wrench (f, τ) at c does J_cᵀ R f + J_ωᵀ R τ of work.
  """
  nv = dyn.qvel.shape[0]
  n_c = cfg.n_contacts_per_foot
  if cfg.contact_model == "points":
    return dict(JT=dyn.J_contact.reshape(2 * n_c * 3, nv).T)
  centre = jnp.mean(dyn.contact_pos, axis=1, keepdims=True)  # (2, 1, 3)
  offsets = jnp.einsum("fnk,fka->fna", dyn.contact_pos - centre, dyn.foot_rot)  # (p − c)ᵀ R
  half_x = jnp.max(jnp.abs(offsets[..., 0]), axis=1)
  half_y = jnp.max(jnp.abs(offsets[..., 1]), axis=1)
  L = jnp.maximum(half_x, half_y)
  Rt = jnp.swapaxes(dyn.foot_rot, 1, 2)
  J_c = jnp.mean(dyn.J_contact, axis=1)  # (2, 3, nv)
  J6 = jnp.concatenate([Rt @ J_c, L[:, None, None] * (Rt @ dyn.J_foot[:, 3:])], axis=1)
  return dict(JT=J6.reshape(12, nv).T, offsets=offsets, half_x=half_x, half_y=half_y,
              torque_scale=L)


def corner_forces(dyn, cmap, wrenches):
  """Least-norm corner forces (2, n_c, 3), world frame, of the feet's scaled wrenches (2, 6).

  For the diagnostics of the "wrench" model: f = D w with D = Gmᵀ (Gm Gmᵀ + εI)⁻¹, Gm the
  (6, 3 n_c) grasp map of sole-frame corner forces, inverted with the LAPACK-free sweep (batched
  LAPACK calls can deadlock jaxlib on small CPUs).
  """
  out = []
  for f in range(2):
    r = cmap["offsets"][f]
    n_c = r.shape[0]
    eye = jnp.eye(3, dtype=r.dtype)
    skew = [jnp.cross(jnp.broadcast_to(ri, (3, 3)), eye).T for ri in r]  # [r_i]×
    Gm = jnp.concatenate([jnp.tile(eye, (1, n_c)), jnp.concatenate(skew, axis=1)], axis=0)
    D = Gm.T @ dense_ip.sweep_inverse(Gm @ Gm.T + 1e-6 * jnp.eye(6, dtype=r.dtype), 6)
    w = wrenches[f].at[3:].multiply(cmap["torque_scale"][f])  # (f, τ)
    out.append((D @ w).reshape(n_c, 3) @ dyn.foot_rot[f].T)
  return jnp.stack(out)


def build_qp(dyn, ref: TaskReferences, cfg: WBCConfig, mu=None):
  """Stacks tasks and limits into a fixed-shape QP. Returns (qp, aux) with aux for diagnostics."""
  dtype = dyn.M.dtype
  nv = dyn.qvel.shape[0]
  nc = 2 * cfg.n_contacts_per_foot
  cmap = contact_map(dyn, cfg)
  n_f = cmap["JT"].shape[1]
  act = jnp.array(cfg.actuated_dofs)
  tau_max = jnp.asarray(cfg.torque_limits, dtype)
  mass = dyn.mass
  f_scale = mass * GRAVITY
  b = cfg.b
  kp = lambda w: w * w
  kd = lambda w: 2.0 * cfg.zeta * w
  h = dyn.h - dyn.qfrc_passive  # bias minus passive (damping) forces

  def rows(J):  # (k, nv) task on q̈ -> (k, n) with a zero force block
    return jnp.concatenate([J, jnp.zeros((J.shape[0], n_f), dtype)], axis=1)

  # CoM from the DCM law.
  xi, v_cmd, com_acc = dcm_law(dyn.com, dyn.com_vel, ref.dcm, ref.vrp, b, cfg.k_xi)
  objectives = [qplib.least_squares(rows(dyn.J_com), com_acc - dyn.Jdot_qdot_com, cfg.w_com)]

  # Feet: swing tracking or stance hold, same rows either way.
  foot_vel6 = jnp.einsum("fkv,v->fk", dyn.J_foot, dyn.qvel)  # (2, 6)
  for f in range(2):
    s = ref.stance[f]
    p, v, w = dyn.foot_pos[f], foot_vel6[f, :3], foot_vel6[f, 3:]
    a_swing = (ref.foot_acc[f] + kp(cfg.foot_omega) * (ref.foot_pos[f] - p)
               + kd(cfg.foot_omega) * (ref.foot_vel[f] - v))
    w_ref = jnp.array([0.0, 0.0, 1.0], dtype) * ref.foot_yaw_rate[f]
    e_rot = rotation_error(rotz(ref.foot_yaw[f]), dyn.foot_rot[f])
    al_swing = kp(cfg.foot_rot_omega) * e_rot + kd(cfg.foot_rot_omega) * (w_ref - w)
    a_lin = s * (-cfg.stance_damping * v) + (1.0 - s) * a_swing
    a_ang = s * (-cfg.stance_damping * w) + (1.0 - s) * al_swing
    # Angular rows in the foot frame, so a line foot can leave its roll (about x) free.
    R = dyn.foot_rot[f]
    J6 = jnp.concatenate([dyn.J_foot[f, :3], R.T @ dyn.J_foot[f, 3:]], axis=0)
    target = jnp.concatenate([a_lin - dyn.Jdot_qdot_foot[f, :3],
                              R.T @ (a_ang - dyn.Jdot_qdot_foot[f, 3:])])
    w_rot = s * cfg.w_stance + (1.0 - s) * cfg.w_swing_rot
    roll_w = 0.0 if cfg.line_foot else 1.0
    wt = jnp.concatenate([
        jnp.full((3,), s * cfg.w_stance + (1.0 - s) * cfg.w_swing, dtype),
        jnp.array([roll_w, 1.0, 1.0], dtype) * w_rot])
    objectives.append(qplib.least_squares(rows(J6), target, wt))

  # Torso upright, facing the feet's mean yaw.
  yaw = jnp.arctan2(jnp.sum(jnp.sin(ref.foot_yaw)), jnp.sum(jnp.cos(ref.foot_yaw)))
  e_torso = rotation_error(rotz(yaw), dyn.torso_rot)
  a_torso = kp(cfg.torso_omega) * e_torso - kd(cfg.torso_omega) * dyn.torso_angvel
  objectives.append(qplib.least_squares(rows(dyn.J_torso_rot), a_torso - dyn.Jdot_qdot_torso,
                                        cfg.w_torso))

  # Posture on the actuated joints.
  q_act = dyn.qpos[jnp.array(cfg.actuated_qpos)]
  qd_act = dyn.qvel[act]
  S = jnp.zeros((act.shape[0], nv), dtype).at[jnp.arange(act.shape[0]), act].set(1.0)
  a_post = kp(cfg.posture_omega) * (jnp.asarray(cfg.q_home, dtype) - q_act) \
      - kd(cfg.posture_omega) * qd_act
  objectives.append(qplib.least_squares(rows(S), a_post, cfg.w_posture))
  objectives.append(qplib.regularization(jnp.concatenate([
      jnp.full((nv,), cfg.w_qacc, dtype), jnp.full((n_f,), cfg.w_force, dtype)])))

  # Floating-base dynamics, rows scaled by the weight.
  JT_scaled = cmap["JT"] * f_scale  # (nv, n_f): generalized force of f̃
  A_eq = jnp.concatenate([dyn.M[:6], -JT_scaled[:6]], axis=1) / f_scale
  b_eq = -h[:6] / f_scale
  mu = jnp.asarray(cfg.mu if mu is None else mu, dtype)
  if cfg.contact_model == "points":
    stance_pts = jnp.repeat(ref.stance, cfg.n_contacts_per_foot).astype(dtype)
    contact = qplib.friction_and_normal_limits(nc, nv, mu, stance_pts,
                                               jnp.asarray(cfg.f_min, dtype),
                                               jnp.asarray(cfg.f_max, dtype))
  else:  # the same corner pyramids (μ/√2, as above) and per-point bounds, summed per foot
    mu_feet = jnp.min(jnp.broadcast_to(mu, (nc,)).reshape(2, -1), axis=1) / jnp.sqrt(2.0)
    n_c = cfg.n_contacts_per_foot
    contact = qplib.contact_wrench_cone(nv, mu_feet, cmap["half_x"], cmap["half_y"],
                                        ref.stance.astype(dtype),
                                        jnp.asarray(n_c * cfg.f_min, dtype),
                                        jnp.asarray(n_c * cfg.f_max, dtype),
                                        torque_scale=cmap["torque_scale"])
  # Torque limits, each row scaled by its limit.
  torque = qplib.torque_limits(dyn.M[act] / tau_max[:, None], JT_scaled[act] / tau_max[:, None],
                               h[act] / tau_max, jnp.ones_like(tau_max))
  # Effort: ‖τ/τ_max‖², which also fixes the internal contact forces that the tasks leave free.
  objectives.append(qplib.least_squares(torque.G[: act.shape[0]], -h[act] / tau_max, cfg.w_torque))
  problem = qplib.stack(objectives, [contact, torque], qplib.Constraint(A_eq, b_eq))
  aux = dict(xi=xi, v_cmd=v_cmd, com_acc=com_acc, JT_scaled=JT_scaled, h=h, f_scale=f_scale,
             q_act=q_act, qd_act=qd_act, contact_map=cmap)
  return problem, aux


def torques_from_solution(dyn, cfg: WBCConfig, x, JT=None):
  """τ = S (M q̈ + h − q_passive − Jᵀ f) for a QP solution x = [q̈, f̃]. Returns (nu,).

  JT: the (nv, n_f) map of the force variables (`contact_map(dyn, cfg)["JT"]`, computed when None).
  """
  nv = dyn.qvel.shape[0]
  act = jnp.array(cfg.actuated_dofs)
  f = x[nv:] * dyn.mass * GRAVITY
  JT = contact_map(dyn, cfg)["JT"] if JT is None else JT
  h = dyn.h - dyn.qfrc_passive
  return (dyn.M[act] @ x[:nv] + h[act] - JT[act] @ f)


def rejection(sol: qplib.Solution, tau_qp: jax.Array, cfg: WBCConfig) -> jax.Array:
  """Why a QP result is not used: (4,) bool per `REJECTION_REASONS`, none set if it is.

  "nonfinite": x or the torques τ (nu,) from it are not finite; otherwise each tolerance of `cfg`
  that the solve misses: "equality" (`eq_tol` on ‖A x − b‖∞, the floating base's unbalanced
  wrench as a share of the weight), "inequality" (`ineq_tol` on max(G x − h, 0), shares of the
  weight and of the torque limits) and "complementarity" (`gap_tol` on `qp.Solution.gap`: the
  interior point stopped short of optimality). A non-finite result sets only "nonfinite".
  """
  finite = sol.finite & jnp.all(jnp.isfinite(tau_qp))
  return jnp.stack([~finite, finite & ~(sol.eq_residual < cfg.eq_tol),
                    finite & ~(sol.ineq_violation < cfg.ineq_tol),
                    finite & ~(sol.gap < cfg.gap_tol)])


def control(dyn, ref: TaskReferences, cfg: WBCConfig, mu=None):
  # Full float32 matmuls: on GPUs the default precision (TF32) ruins the interior point's accuracy.
  with jax.default_matmul_precision("highest"):
    return _control(dyn, ref, cfg, mu)


def _control(dyn, ref: TaskReferences, cfg: WBCConfig, mu=None):
  """The whole-body controller.

  Args:
    dyn: a `wbc_jax.Dynamics` (from MJX or plain MuJoCo), of the model this controller believes in.
    ref: task references (see `TaskReferences`; `from_planner` builds them from `mjx_dcm`).
    cfg: gains, weights and the robot's static description.
    mu: optional friction coefficient(s) of the contacts (default `cfg.mu`).

  Returns:
    (torques (nu,), Diagnostics). Torques are clipped to the limits and always finite.
  """
  dtype = dyn.M.dtype
  problem, aux = build_qp(dyn, ref, cfg, mu)
  sol = qplib.solve(problem, cfg.iterations, cfg.qp_solver)
  nv = dyn.qvel.shape[0]
  act = jnp.array(cfg.actuated_dofs)
  tau_max = jnp.asarray(cfg.torque_limits, dtype)
  qacc, f_tilde = sol.x[:nv], sol.x[nv:]
  tau_qp = torques_from_solution(dyn, cfg, sol.x, aux["contact_map"]["JT"])

  rejected = rejection(sol, tau_qp, cfg)
  ok = ~jnp.any(rejected)
  # Fallback: joint PD with gravity compensation, gains scaled by each joint's inertia.
  w = cfg.fallback_omega
  m_jj = dyn.M[act, act]
  tau_fb = aux["h"][act] + m_jj * (w * w * (jnp.asarray(cfg.q_home, dtype) - aux["q_act"])
                                   - 2.0 * w * aux["qd_act"])
  tau_fb = jnp.where(jnp.isfinite(tau_fb), tau_fb, 0.0)
  tau = jnp.where(ok, tau_qp, tau_fb)
  tau = jnp.clip(tau, -tau_max, tau_max)

  f_ok = jnp.where(ok, f_tilde, 0.0) * aux["f_scale"]
  if cfg.contact_model == "points":
    forces = f_ok.reshape(2, cfg.n_contacts_per_foot, 3)
  else:
    forces = corner_forces(dyn, aux["contact_map"], f_ok.reshape(2, 6))
  diag = Diagnostics(
      dcm_error=jnp.linalg.norm(aux["xi"] - ref.dcm),
      foot_error=jnp.linalg.norm(dyn.foot_pos - ref.foot_pos, axis=-1),
      vrp_command=aux["v_cmd"],
      com_acc_des=aux["com_acc"],
      contact_forces=forces,
      qacc=jnp.where(ok, qacc, 0.0),
      eq_residual=jnp.where(sol.finite, sol.eq_residual, jnp.inf),
      ineq_violation=jnp.where(sol.finite, sol.ineq_violation, jnp.inf),
      fallback=~ok,
      saturation=jnp.mean(jnp.abs(tau) >= 0.999 * tau_max),
      gap=jnp.where(sol.finite, sol.gap, jnp.inf),
      rejected=rejected,
  )
  return tau, diag
