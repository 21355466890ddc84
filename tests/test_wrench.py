"""The "wrench" contact model: one 6D wrench per foot in the contact wrench cone."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

import robots
from wbc_jax import controller
from wbc_jax import qp as qplib
from wbc_jax import walk

X, Y, MU = 0.1, 0.05, 0.7
CORNERS = np.array([[X, Y, 0], [X, -Y, 0], [-X, Y, 0], [-X, -Y, 0]])


def _cone_rows():
  c = qplib.contact_wrench_cone(0, jnp.array([MU, MU]), jnp.array([X, X]), jnp.array([Y, Y]),
                                jnp.array([1.0, 0.0]), jnp.asarray(0.0), jnp.asarray(10.0))
  return np.asarray(c.G), np.asarray(c.h)


def _corner_lp_feasible(w):
  """Whether four corner forces in the pyramids |f_x|, |f_y| ≤ μ f_z exert the wrench w."""
  A = np.zeros((6, 12))
  G = []
  for i, r in enumerate(CORNERS):
    A[:3, 3 * i:3 * i + 3] = np.eye(3)
    A[3:, 3 * i:3 * i + 3] = [[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]]
    for row in ([1, 0, -MU], [-1, 0, -MU], [0, 1, -MU], [0, -1, -MU]):
      g = np.zeros(12)
      g[3 * i:3 * i + 3] = row
      G.append(g)
  res = linprog(np.zeros(12), A_ub=np.array(G), b_ub=np.zeros(16), A_eq=A, b_eq=w,
                bounds=[(None, None)] * 12)
  return res.status == 0


def test_cone_is_exactly_the_corner_pyramids():
  G, h = _cone_rows()
  assert G.shape == (36, 12) and h.shape == (36,)
  cone = G[:16, :6]
  rng = np.random.default_rng(0)
  # Every wrench of corner forces inside the pyramids satisfies the 16 rows ...
  for _ in range(300):
    fz = rng.uniform(0, 1, 4)
    f = np.stack([rng.uniform(-1, 1, 4) * MU * fz, rng.uniform(-1, 1, 4) * MU * fz, fz], 1)
    w = np.concatenate([f.sum(0), np.cross(CORNERS, f).sum(0)])
    assert (cone @ w).max() <= 1e-12
  # ... and a wrench satisfies them exactly when some corner forces exert it (LP).
  inside = 0
  for _ in range(150):
    w = np.concatenate([rng.uniform(-0.7, 0.7, 2), [1.0], rng.uniform(-0.1, 0.1, 2),
                        rng.uniform(-0.08, 0.08, 1)])
    ok = (cone @ w).max() <= 1e-9
    inside += ok
    assert ok == _corner_lp_feasible(w), w
  assert 10 < inside < 140  # both sides of the boundary were sampled


def test_normal_rows_and_swing():
  G, h = _cone_rows()
  # Stance foot (first): f_min ≤ f_z ≤ f_max; swing foot (second): f_z ≤ 0, so its cone is {0}.
  np.testing.assert_array_equal(G[16, :6], [0, 0, -1, 0, 0, 0])
  np.testing.assert_array_equal(G[17, :6], [0, 0, 1, 0, 0, 0])
  assert h[17] == 10.0 and h[35] == 0.0
  assert np.all(G[:18, 6:] == 0) and np.all(G[18:, :6] == 0)  # feet decoupled
  res = linprog(-np.eye(12)[8], A_ub=G, b_ub=h, bounds=[(None, None)] * 12)  # max swing f_z
  assert res.status == 0 and abs(res.x[8]) < 1e-9


@pytest.fixture(scope="module")
def h1_wrench(standing):
  r, dyn, ref = standing("h1_2")
  return r, dyn, ref, controller.WBCConfig.for_robot(r, contact_model="wrench")


@pytest.mark.slow
def test_wrench_qp_is_30_variables_and_stands_analytically(h1_wrench, cast):
  r, dyn, ref, cfg = h1_wrench
  problem, _ = jax.jit(controller.build_qp, static_argnums=2)(cast(dyn, jnp.float32),
                                                              cast(ref, jnp.float32), cfg)
  assert problem.Q.shape == (r.nv + 12, r.nv + 12) and problem.G.shape == (36 + 2 * r.nu, r.nv + 12)
  tau, diag = jax.jit(controller.control, static_argnums=2)(cast(dyn, jnp.float32),
                                                            cast(ref, jnp.float32), cfg)
  weight = r.total_mass * 9.81
  f = np.asarray(diag.contact_forces)  # least-norm corner forces of the wrenches
  assert not bool(diag.fallback)
  assert f[..., 2].sum() == pytest.approx(weight, rel=1e-3)
  assert f[0, :, 2].sum() == pytest.approx(0.5 * weight, rel=1e-3)
  assert np.abs(f[..., :2].sum(axis=(0, 1))).max() < 1e-3 * weight
  tau = np.asarray(tau)
  n = r.dof_per_leg
  mirror = np.array([-1 if l.mirror_range else 1 for l in robots.h1_2.PARAMS.legs])
  np.testing.assert_allclose(tau[:n], mirror * tau[n:], atol=1e-3 * np.abs(tau).max())
  # The same physics as the point model: the torques agree to a few percent of the largest.
  tau_pts, _ = jax.jit(controller.control, static_argnums=2)(
      cast(dyn, jnp.float32), cast(ref, jnp.float32),
      controller.WBCConfig.for_robot(r, contact_model="points"))
  assert np.abs(tau - np.asarray(tau_pts)).max() < 0.05 * np.abs(tau).max()


@pytest.mark.slow
def test_wrench_swing_foot_carries_nothing_and_float32_is_accurate(h1_wrench, standing,
                                                                    cast):
  r, dyn, ref, cfg = h1_wrench
  ctl = jax.jit(controller.control, static_argnums=2)
  one_foot = ref._replace(stance=np.array([1.0, 0.0]))
  tau, diag = ctl(cast(dyn, jnp.float32), cast(one_foot, jnp.float32), cfg)
  assert np.abs(np.asarray(diag.contact_forces)[1]).max() < 1e-3 * r.total_mass * 9.81
  assert np.all(np.isfinite(np.asarray(tau)))
  worst = 0.0
  for seed in range(3):
    _, dyn_p, ref_p = standing("h1_2", perturb=0.02, seed=seed)
    ref_p = ref_p._replace(dcm=ref_p.dcm + np.array([0.02, -0.01, 0.0]))
    with jax.enable_x64(True):
      tau64, d64 = ctl(cast(dyn_p, jnp.float64), cast(ref_p, jnp.float64), cfg)
    tau32, d32 = ctl(cast(dyn_p, jnp.float32), cast(ref_p, jnp.float32), cfg)
    assert not bool(d32.fallback) and not bool(d64.fallback)
    worst = max(worst, np.abs(np.asarray(tau32) - np.asarray(tau64)).max()
                / np.abs(np.asarray(tau64)).max())
  assert worst < 1e-3


def test_config_rejects_unknown_contact_model():
  with pytest.raises(ValueError, match="contact_model"):
    controller.WBCConfig.for_robot(robots.load("bruce"), contact_model="patch")


def test_defaults_are_wrench_for_flat_feet_and_points_for_line_feet():
  for name, model, iters, n_vars in [("kangaroo", "wrench", 14, 30), ("h1_2", "wrench", 14, 30),
                                     ("bruce", "points", 18, 28)]:
    r = robots.load(name)
    cfg = controller.WBCConfig.for_robot(r)
    assert (cfg.contact_model, cfg.iterations) == (model, iters), name
    assert r.mj_model.nv + (12 if model == "wrench" else 3 * r.contact_site_ids.size) == n_vars
  # Overrides win, and the budget follows an overridden model unless it is given too.
  r = robots.load("h1_2")
  assert controller.WBCConfig.for_robot(r, contact_model="points").iterations == 20
  assert controller.WBCConfig.for_robot(r, iterations=25).iterations == 25


@pytest.mark.slow
def test_kangaroo_walks_with_point_forces_too():
  # The default (wrench) walks in test_wbc; the paper's point-force QP must keep walking.
  out = walk.walk("kangaroo", "0.2,0,0", 2.5, "mujoco", wbc_overrides={"contact_model": "points"})
  assert not out["fell"] and out["qp_fallbacks"] == 0
  assert out["dcm_error_cm_mean"] < 3.0 and out["foot_error_cm_mean"] < 1.0


@pytest.mark.slow
def test_wrench_controller_with_dense_solver_uses_no_lapack(h1_wrench):
  # The env's CPU batches rely on this ("auto" is "dense" on a CPU): batched LAPACK calls
  # can deadlock jaxlib on small CPUs, and the wrench diagnostics must not bring one back.
  _, dyn, ref, cfg = h1_wrench
  dense = controller.WBCConfig.for_robot(robots.load("h1_2"), contact_model="wrench",
                                         qp_solver="dense")
  batch = lambda t: jax.tree.map(lambda a: jnp.stack([jnp.asarray(a, jnp.float32)] * 4), t)
  hlo = jax.jit(jax.vmap(lambda d, r: controller.control(d, r, dense))).lower(
      batch(dyn), batch(ref)).as_text()
  assert "lapack" not in hlo
  points = dataclasses.replace(dense, contact_model="points")
  assert "lapack" not in jax.jit(jax.vmap(lambda d, r: controller.control(d, r, points))).lower(
      batch(dyn), batch(ref)).as_text()
