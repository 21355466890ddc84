"""Which float32 QP results the whole-body controller uses (`wbc_jax.controller.rejection`).

A truly infeasible QP is rejected for what it violates, an equality residual, a solve stopped short
of optimality and a non-finite result each for theirs; whole-body QPs of randomized noisy states,
which the plain float32 interior point got wrong, are solved within 1e-3 of float64 by the
stabilized one and accepted; the env logs every reason.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robots
from train.envs import tick as tick_lib
from wbc_jax import controller
from wbc_jax import dense_ip
from wbc_jax import qp as qplib

REASONS = controller.REJECTION_REASONS
# Whole-body QPs (float32, as the env built them) of noisy base states and true oracle states at
# β = 1, recorded by `benchmarks/fallbacks.py`: three per robot, each rejected by qpax's float32
# iteration (`stabilize=False`) in the rollout and off by more than 1e-2 of the torques against
# float64.
HARD_QPS = Path(__file__).parent / "data" / "wbc_noisy_hard_qps.npz"

# min ½‖x‖² + qᵀx  s.t.  x0 + x1 = 1,  x0 ≤ 0.2,  −x1 ≤ 0.3; x0's bound is active at the optimum.
_Q, _q = np.eye(4), np.array([0.3, -0.2, 0.1, 0.5])
_A, _b = np.array([[1.0, 1.0, 0.0, 0.0]]), np.array([1.0])
_G, _h = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]]), np.array([0.2, 0.3])

_solve = jax.jit(qplib.solve, static_argnums=(1, 2))


@pytest.fixture(scope="module")
def cfg():
  return controller.WBCConfig.for_robot(robots.load("bruce"))  # the default tolerances


def _qp(Q, q, A, b, G, h, dtype=jnp.float32):
  return qplib.QP(*[jnp.asarray(np.asarray(a, np.float64), dtype) for a in (Q, q, A, b, G, h)])


def _reasons(sol, cfg, tau=np.zeros(3)):
  flags = np.asarray(controller.rejection(sol, jnp.asarray(tau, jnp.float32), cfg))
  return {name for name, on in zip(REASONS, flags) if on}


def test_feasible_qp_is_accepted(cfg):
  sol = _solve(_qp(_Q, _q, _A, _b, _G, _h), 20, "dense")
  assert _reasons(sol, cfg) == set()
  np.testing.assert_allclose(np.asarray(sol.x), [0.2, 0.8, -0.1, -0.5], atol=1e-5)


def test_infeasible_inequalities_are_rejected_for_them(cfg):
  # x0 ≤ −1 and −x0 ≤ −1: no feasible point. The multipliers grow without bound, but the iterate
  # stays finite (capped) and shows the violation; the equality still holds.
  G = np.array([[1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]])
  sol = _solve(_qp(_Q, _q, _A, _b, G, np.array([-1.0, -1.0])), 20, "dense")
  reasons = _reasons(sol, cfg)
  assert "inequality" in reasons and not reasons & {"nonfinite", "equality"}, reasons
  assert float(sol.ineq_violation) > 0.5


def test_equality_residual_is_rejected_for_it(cfg):
  # The optimum above judged as a solution of x0 + x1 = 1.5: in the WBC's terms, a floating base
  # left with an unbalanced wrench of half the weight; its inequalities and complementarity hold.
  res = dense_ip.solve(*_qp(_Q, _q, _A, _b, _G, _h), 20)
  sol = qplib.solution(_qp(_Q, _q, _A, _b + 0.5, _G, _h), res.x, res.s, res.z)
  assert _reasons(sol, cfg) == {"equality"}


def test_solve_stopped_short_is_rejected_for_complementarity(cfg):
  # Two steps from the initial point with a large cost gradient: feasible, far from optimal.
  sol = _solve(_qp(_Q, 100.0 * _q, _A, _b, _G, _h), 2, "dense")
  assert _reasons(sol, cfg) == {"complementarity"}
  assert float(_solve(_qp(_Q, 100.0 * _q, _A, _b, _G, _h), 20, "dense").gap) < cfg.gap_tol


def test_non_finite_result_is_rejected_as_non_finite(cfg):
  q = _q.copy()
  q[0] = np.nan
  assert _reasons(_solve(_qp(_Q, q, _A, _b, _G, _h), 20, "dense"), cfg) == {"nonfinite"}
  # A finite solve whose torques are not (a non-finite state) is rejected the same way.
  sol = _solve(_qp(_Q, _q, _A, _b, _G, _h), 20, "dense")
  assert _reasons(sol, cfg, tau=[0.0, np.nan, 0.0]) == {"nonfinite"}


def _torques(G, h, x, tau_max, nu):
  """τ (B, nu) of solutions x of whole-body QPs: `build_qp` stacks the rows ±τ/τ_max ≤ 1 last."""
  T = G[:, -2 * nu:-nu]
  return tau_max * (np.einsum("bij,bj->bi", T, x) + 0.5 * (h[:, -nu:] - h[:, -2 * nu:-nu]))


@pytest.mark.parametrize("robot", ["kangaroo", "h1_2", "bruce"])
def test_noisy_state_qps_are_solved_and_accepted(robot):
  cfg = controller.WBCConfig.for_robot(robots.load(robot))
  nu, tau_max = len(cfg.torque_limits), np.asarray(cfg.torque_limits)
  data = np.load(HARD_QPS)
  batch = [data[f"{robot}_{k}"] for k in ("Q", "q", "A", "b", "G", "h")]
  G, h = (np.asarray(a, np.float64) for a in batch[4:])
  with jax.enable_x64(True):
    x64 = jax.vmap(lambda *a: dense_ip.solve(*a, 60).x)(*[jnp.asarray(a, jnp.float64)
                                                           for a in batch])
    t64 = _torques(G, h, np.asarray(x64), tau_max, nu)
  err = lambda x: (np.abs(_torques(G, h, np.asarray(x, np.float64), tau_max, nu) - t64).max(axis=1)
                   / np.abs(t64).max(axis=1))
  args = [jnp.asarray(a, jnp.float32) for a in batch]
  with jax.default_matmul_precision("highest"):
    plain = jax.jit(jax.vmap(
        lambda *a: dense_ip.solve(*a, cfg.iterations, stabilize=False).x))(*args)
    sols = jax.jit(jax.vmap(lambda *a: qplib.solve(qplib.QP(*a), cfg.iterations, "dense")))(*args)
  # qpax's iteration goes wrong on these in float32; where exactly depends on rounding (the
  # batch's vectorization), so only its worst case is asserted.
  assert err(plain).max() > 1e-2, err(plain)
  assert np.all(err(sols.x) < 1e-3), err(sols.x)
  flags = jax.vmap(lambda s: controller.rejection(s, jnp.zeros(nu), cfg))(sols)
  assert not np.any(np.asarray(flags)), np.asarray(flags)


def test_env_logs_every_reason():
  for who in ("base", "oracle"):
    assert f"qp_fallback_{who}" in tick_lib.METRICS
    assert {f"qp_fallback_{who}_{r}" for r in REASONS} <= set(tick_lib.METRICS)
