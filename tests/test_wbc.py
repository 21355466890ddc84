"""The whole-body QP: analytic standing solution, float32 vs float64 vs PIQP, and fallbacks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robots
from wbc_jax import controller
from wbc_jax import qp as qplib


@pytest.fixture(scope="module")
def h1(standing):
  r, dyn, ref = standing("h1_2")
  cfg = controller.WBCConfig.for_robot(r)
  return r, dyn, ref, cfg


def test_standing_symmetric_load_is_analytic(h1, cast):
  r, dyn, ref, cfg = h1
  tau, diag = jax.jit(controller.control, static_argnums=2)(cast(dyn, jnp.float32),
                                                            cast(ref, jnp.float32), cfg)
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
@pytest.mark.slow
def test_float32_matches_float64_and_piqp(name, standing, cast):
  r, _, _ = standing(name)
  cfg = controller.WBCConfig.for_robot(r)
  build = jax.jit(controller.build_qp, static_argnums=2)
  ctl = jax.jit(controller.control, static_argnums=2)
  worst = 0.0
  for seed in range(4):
    _, dyn, ref = standing(name, perturb=0.02, seed=seed)
    # Ask for a CoM push so the friction and torque rows matter.
    ref = ref._replace(dcm=ref.dcm + np.array([0.02, -0.01, 0.0]))
    with jax.enable_x64(True):
      tau64, diag64 = ctl(cast(dyn, jnp.float64), cast(ref, jnp.float64), cfg)
      problem64, _ = build(cast(dyn, jnp.float64), cast(ref, jnp.float64), cfg)
      dyn64 = cast(dyn, jnp.float64)
      tau_qpax = np.asarray(controller.torques_from_solution(dyn64, cfg,
                                                             qplib.solve(problem64, 40).x))
      tau_piqp = np.asarray(controller.torques_from_solution(dyn64, cfg, _piqp_solve(problem64)))
    # The float64 interior point and PIQP (the paper's solver) agree on the torques.
    np.testing.assert_allclose(tau_qpax, tau_piqp, atol=1e-4 * np.abs(tau_piqp).max())
    tau32, diag32 = ctl(cast(dyn, jnp.float32), cast(ref, jnp.float32), cfg)
    assert not bool(diag32.fallback) and not bool(diag64.fallback)
    rel = np.abs(np.asarray(tau32) - np.asarray(tau64)).max() / np.abs(np.asarray(tau64)).max()
    worst = max(worst, rel)
  assert worst < 1e-3


@pytest.mark.slow
def test_infeasible_qp_falls_back_without_nan(h1, cast):
  r, dyn, ref, _ = h1
  # Torque limits far below what standing needs: no feasible point.
  weak = controller.WBCConfig.for_robot(r, torque_limits=tuple(1e-3 for _ in range(r.nu)))
  tau, diag = jax.jit(controller.control, static_argnums=2)(cast(dyn, jnp.float32),
                                                            cast(ref, jnp.float32), weak)
  assert bool(diag.fallback)
  assert np.all(np.isfinite(np.asarray(tau)))
  assert np.all(np.abs(np.asarray(tau)) <= 1e-3 + 1e-9)
  # Rejected for what it violates: the iterate stays finite on an infeasible QP.
  reasons = dict(zip(controller.REJECTION_REASONS, np.asarray(diag.rejected)))
  assert reasons["inequality"] and not reasons["nonfinite"], reasons


def test_nan_state_falls_back_without_nan(h1, cast):
  r, dyn, ref, cfg = h1
  bad = dyn.replace(qvel=np.full_like(np.asarray(dyn.qvel), np.nan))
  tau, diag = jax.jit(controller.control, static_argnums=2)(cast(bad, jnp.float32),
                                                            cast(ref, jnp.float32), cfg)
  assert bool(diag.fallback)
  assert np.all(np.isfinite(np.asarray(tau)))
  assert np.asarray(diag.rejected).tolist() == [True, False, False, False]  # "nonfinite" only


def test_swing_foot_carries_no_force(h1, cast):
  r, dyn, ref, cfg = h1
  ref = ref._replace(stance=np.array([1.0, 0.0]))
  tau, diag = jax.jit(controller.control, static_argnums=2)(cast(dyn, jnp.float32),
                                                            cast(ref, jnp.float32), cfg)
  f = np.asarray(diag.contact_forces)
  assert np.abs(f[1]).max() < 1e-3 * r.total_mass * 9.81
  assert np.all(np.isfinite(np.asarray(tau)))


def test_config_rejects_bad_values():
  r = robots.load("bruce")
  with pytest.raises(ValueError, match="com_height"):
    controller.WBCConfig.for_robot(r, com_height=-1.0)
  with pytest.raises(ValueError, match="iterations"):
    controller.WBCConfig.for_robot(r, iterations=0)
