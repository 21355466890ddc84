"""The whole-body QP: analytic standing solution, float32 vs float64 vs PIQP, and fallbacks."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import robots
import wbc_jax
from wbc_jax import controller as C
from wbc_jax import qp as qplib


def _standing(name, perturb=0.0, seed=0):
  r = robots.load(name)
  m = r.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  if perturb:
    rng = np.random.default_rng(seed)
    d.qpos[7:] += perturb * rng.normal(size=m.nq - 7)
    d.qvel[:] = 5 * perturb * rng.normal(size=m.nv)
  wbc_jax.forward_mujoco(m, d)
  spec = wbc_jax.DynamicsSpec.from_robot(r)
  dyn = wbc_jax.from_mujoco(m, d, spec)
  com = np.asarray(dyn.com)
  ref = C.TaskReferences(
      dcm=com, vrp=com, foot_pos=np.asarray(dyn.foot_pos), foot_vel=np.zeros((2, 3)),
      foot_acc=np.zeros((2, 3)), foot_yaw=np.zeros(2), foot_yaw_rate=np.zeros(2),
      stance=np.ones(2))
  return r, dyn, ref


def _cast(tree, dtype):
  return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)


@pytest.fixture(scope="module")
def h1():
  r, dyn, ref = _standing("h1_2")
  cfg = C.WBCConfig.for_robot(r)
  return r, dyn, ref, cfg


def test_standing_symmetric_load_is_analytic(h1):
  r, dyn, ref, cfg = h1
  tau, diag = jax.jit(C.control, static_argnums=2)(_cast(dyn, jnp.float32),
                                                   _cast(ref, jnp.float32), cfg)
  f = np.asarray(diag.contact_forces)  # (2, 4, 3)
  weight = r.total_mass * 9.81
  assert not bool(diag.fallback)
  # Static equilibrium: the normal forces carry the weight, split evenly between the feet.
  assert f[..., 2].sum() == pytest.approx(weight, rel=1e-3)
  assert f[0, :, 2].sum() == pytest.approx(0.5 * weight, rel=1e-3)
  # No net tangential force (the CoM does not accelerate); the feet's forces mirror each other.
  assert np.abs(f[..., :2].sum(axis=(0, 1))).max() < 1e-3 * weight
  np.testing.assert_allclose(f[0, :, 0].sum(), f[1, :, 0].sum(), atol=1e-3 * weight)
  np.testing.assert_allclose(f[0, :, 1].sum(), -f[1, :, 1].sum(), atol=1e-3 * weight)
  assert np.abs(np.asarray(diag.qacc)).max() < 1e-2  # stand still (rad/s², m/s²)
  # Mirror symmetry of the torques: pitch joints equal, roll/yaw joints opposite.
  tau = np.asarray(tau)
  n = r.dof_per_leg
  mirror = np.array([-1 if l.mirror_range else 1 for l in robots.h1_2.PARAMS.legs])
  np.testing.assert_allclose(tau[:n], mirror * tau[n:], atol=1e-3 * np.abs(tau).max())


def _piqp_solve(problem):
  import piqp
  s = piqp.DenseSolver()
  s.settings.eps_abs = 1e-10
  s.settings.eps_rel = 1e-10
  P = np.asfortranarray(np.asarray(problem.Q, np.float64))
  s.setup(P, np.asarray(problem.q, np.float64), np.asfortranarray(np.asarray(problem.A, np.float64)),
          np.asarray(problem.b, np.float64), np.asfortranarray(np.asarray(problem.G, np.float64)),
          None, np.asarray(problem.h, np.float64))
  status = s.solve()
  assert status == piqp.PIQP_SOLVED
  return np.asarray(s.result.x)


@pytest.mark.parametrize("name", ["h1_2", "bruce"])
def test_float32_matches_float64_and_piqp(name):
  r, _, _ = _standing(name)
  cfg = C.WBCConfig.for_robot(r)
  build = jax.jit(C.build_qp, static_argnums=2)
  ctl = jax.jit(C.control, static_argnums=2)
  worst = 0.0
  for seed in range(4):
    _, dyn, ref = _standing(name, perturb=0.02, seed=seed)
    # Ask for a CoM push so the friction and torque rows matter.
    ref = ref._replace(dcm=ref.dcm + np.array([0.02, -0.01, 0.0]))
    with jax.enable_x64(True):
      tau64, diag64 = ctl(_cast(dyn, jnp.float64), _cast(ref, jnp.float64), cfg)
      problem64, _ = build(_cast(dyn, jnp.float64), _cast(ref, jnp.float64), cfg)
      dyn64 = _cast(dyn, jnp.float64)
      tau_qpax = np.asarray(C.torques_from_solution(dyn64, cfg, qplib.solve(problem64, 40).x))
      tau_piqp = np.asarray(C.torques_from_solution(dyn64, cfg, _piqp_solve(problem64)))
    # The float64 interior point and PIQP (the paper's solver) agree on the torques.
    np.testing.assert_allclose(tau_qpax, tau_piqp, atol=1e-4 * np.abs(tau_piqp).max())
    tau32, diag32 = ctl(_cast(dyn, jnp.float32), _cast(ref, jnp.float32), cfg)
    assert not bool(diag32.fallback) and not bool(diag64.fallback)
    rel = np.abs(np.asarray(tau32) - np.asarray(tau64)).max() / np.abs(np.asarray(tau64)).max()
    worst = max(worst, rel)
  assert worst < 1e-3


def test_infeasible_qp_falls_back_without_nan(h1):
  r, dyn, ref, _ = h1
  # Torque limits far below what standing needs: no feasible point.
  weak = C.WBCConfig.for_robot(r, torque_limits=tuple(1e-3 for _ in range(r.nu)))
  tau, diag = jax.jit(C.control, static_argnums=2)(_cast(dyn, jnp.float32),
                                                   _cast(ref, jnp.float32), weak)
  assert bool(diag.fallback)
  assert np.all(np.isfinite(np.asarray(tau)))
  assert np.all(np.abs(np.asarray(tau)) <= 1e-3 + 1e-9)


def test_nan_state_falls_back_without_nan(h1):
  r, dyn, ref, cfg = h1
  bad = dyn.replace(qvel=np.full_like(np.asarray(dyn.qvel), np.nan))
  tau, diag = jax.jit(C.control, static_argnums=2)(_cast(bad, jnp.float32),
                                                   _cast(ref, jnp.float32), cfg)
  assert bool(diag.fallback)
  assert np.all(np.isfinite(np.asarray(tau)))


def test_swing_foot_carries_no_force(h1):
  r, dyn, ref, cfg = h1
  ref = ref._replace(stance=np.array([1.0, 0.0]))
  tau, diag = jax.jit(C.control, static_argnums=2)(_cast(dyn, jnp.float32),
                                                   _cast(ref, jnp.float32), cfg)
  f = np.asarray(diag.contact_forces)
  assert np.abs(f[1]).max() < 1e-3 * r.total_mass * 9.81
  assert np.all(np.isfinite(np.asarray(tau)))


def test_config_rejects_bad_values():
  r = robots.load("bruce")
  with pytest.raises(ValueError, match="com_height"):
    C.WBCConfig.for_robot(r, com_height=-1.0)
  with pytest.raises(ValueError, match="iterations"):
    C.WBCConfig.for_robot(r, iterations=0)
