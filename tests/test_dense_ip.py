"""The fused dense interior point (`wbc_jax.dense_ip`): sweep inverse, padding, float32 accuracy
against float64 qpax on random and on whole-body QPs, the Pallas kernel (interpret mode), and the
controller's fallback on non-finite or infeasible problems."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpax

import robots
from wbc_jax import controller
from wbc_jax import dense_ip
from wbc_jax import qp as qplib
from wbc_jax import walk

SIZES = [(42, 6, 72), (28, 6, 44)]  # (n, m, p) of h1_2/kangaroo and of bruce


def _qpax64(batch, iterations=40):
  with jax.enable_x64(True):
    args = [jnp.asarray(a, jnp.float64) for a in batch]
    x = jax.vmap(lambda *a: qpax.solve_qp(*a, solver_tol=0.0, max_iter=iterations)[0])(*args)
    return np.asarray(x)


def _rel(x, ref):
  return np.max(np.abs(x - ref), axis=-1) / np.max(np.abs(ref), axis=-1)


_dense = jax.jit(dense_ip.solve_batched,
                 static_argnames=("iterations", "backend", "interpret", "sizes", "tiling",
                                  "stabilize"))


def test_sweep_inverse_matches_numpy():
  rng = np.random.default_rng(1)
  with jax.enable_x64(True):
    for K, n in [(16, 6), (32, 28), (64, 42), (64, 64)]:
      X = rng.normal(size=(n, n))
      S = X @ X.T + 0.1 * np.eye(n)
      padded = np.eye(K)
      padded[:n, :n] = S
      inv = np.asarray(jax.jit(dense_ip.sweep_inverse, static_argnums=1)(jnp.asarray(padded), n))
      expect = np.eye(K)
      expect[:n, :n] = np.linalg.inv(S)
      np.testing.assert_allclose(inv, expect, atol=1e-9 * np.abs(expect).max())
    # Tiles (32, 16) holding 42 real pivots: the same inverse as one padded tile.
    Y = rng.normal(size=(42, 42))
    padded = np.eye(48)
    padded[:42, :42] = Y @ Y.T + 0.1 * np.eye(42)
    tiles = ((jnp.asarray(padded[:32, :32]), jnp.asarray(padded[:32, 32:])),
             (None, jnp.asarray(padded[32:, 32:])))
    inv = jax.jit(dense_ip.sweep_inverse_tiled, static_argnums=1)(tiles, (32, 10))
    assert inv[1][0] is None
    expect = np.linalg.inv(padded)
    for (i, j), block in {(0, 0): np.s_[:32, :32], (0, 1): np.s_[:32, 32:],
                          (1, 1): np.s_[32:, 32:]}.items():
      np.testing.assert_allclose(np.asarray(inv[i][j]), expect[block],
                                 atol=1e-9 * np.abs(expect).max())
    # float32 on a well-conditioned matrix
    S = X @ X.T / n + np.eye(n)
    inv32 = np.asarray(dense_ip.sweep_inverse(jnp.asarray(S, jnp.float32), n))
    np.testing.assert_allclose(inv32, np.linalg.inv(S), atol=1e-5 * np.abs(np.linalg.inv(S)).max())


def test_pivot_floor_keeps_a_lost_pivot_finite():
  """A pivot that float32 loses to cancellation (the Schur complement of [[1, 1], [1, 1 + 1e-9]]
  rounds to 0) gives a non-finite inverse without the floor and a finite one with it; the floor
  scales with the precision, and the slack floor maps a NaN to the floor as the kernel does."""
  S = np.eye(16, dtype=np.float32)
  S[:2, :2] = [[1.0, 1.0], [1.0, 1.0 + 1e-9]]
  inv = jax.jit(dense_ip.sweep_inverse, static_argnums=(1, 2))
  assert not np.all(np.isfinite(np.asarray(inv(jnp.asarray(S), 2, 0.0))))
  floored = np.asarray(inv(jnp.asarray(S), 2, None))
  assert np.all(np.isfinite(floored)) and np.abs(floored).max() < 1e7
  assert dense_ip.pivot_floor(jnp.float32) == pytest.approx(dense_ip.PIVOT_FLOOR)
  assert dense_ip.pivot_floor(jnp.float64) < 1e-14
  out = np.asarray(dense_ip._floor(jnp.asarray([np.nan, -np.inf, 0.5, 2.0]), 1.0))
  np.testing.assert_array_equal(out, [1.0, 1.0, 1.0, 2.0])


@pytest.mark.parametrize("n,m,p", SIZES)
@pytest.mark.slow
def test_float32_matches_float64_qpax_on_random_qps(n, m, p, random_qps):
  batch = random_qps(n, m, p, 16, seed=n)
  ref = _qpax64(batch)
  res = _dense(*[jnp.asarray(a, jnp.float32) for a in batch], iterations=20)
  x = np.asarray(res.x)
  assert np.all(np.isfinite(x))
  assert _rel(x, ref).max() < 1e-3
  Q, q, A, b, G, h = batch
  eq = np.abs(np.einsum("bij,bj->bi", A, x) - b).max()
  ineq = np.maximum(np.einsum("bij,bj->bi", G, x) - h, 0.0).max()
  assert eq < 1e-4 * max(1.0, np.abs(b).max())
  assert ineq < 1e-4 * max(1.0, np.abs(h).max())
  # Some inequalities are active at the optimum, so the test exercises the complementarity.
  assert np.any(np.einsum("bij,bj->bi", G, ref) - h > -1e-6)


@pytest.mark.slow
def test_float64_dense_is_qpax_iteration(random_qps):
  """Same algorithm: in float64 the unstabilized dense solver follows qpax's iterates, step for
  step; stabilized, it reaches the same solution and multipliers."""
  batch = random_qps(28, 6, 44, 4, seed=3)
  with jax.enable_x64(True):
    args = [jnp.asarray(a, jnp.float64) for a in batch]
    x_q = jax.vmap(lambda *a: qpax.solve_qp(*a, solver_tol=0.0, max_iter=6)[0])(*args)
    x_d = _dense(*args, iterations=6, stabilize=False).x
    np.testing.assert_allclose(np.asarray(x_d), np.asarray(x_q), rtol=1e-8, atol=1e-9)
    plain = _dense(*args, iterations=30, stabilize=False)
    stable = _dense(*args, iterations=30)
    for a, b in zip(stable, plain):  # x, s, z, y: the multipliers are mapped back to the QP's
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_padding_does_not_change_the_solution(random_qps):
  n, m, p = 32, 16, 64  # exactly the padded sizes: no padding at all
  batch = random_qps(n, m, p, 4, seed=5)
  with jax.enable_x64(True):
    args = [jnp.asarray(a, jnp.float64) for a in batch]
    exact = _dense(*args, iterations=12, sizes=(32, 16, 64))
    padded = _dense(*args, iterations=12, sizes=(64, 32, 128))
    np.testing.assert_allclose(np.asarray(padded.x), np.asarray(exact.x), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.asarray(padded.z), np.asarray(exact.z), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.asarray(padded.y), np.asarray(exact.y), rtol=1e-9, atol=1e-10)
    # Padded rows and variables stay inert: zero x and multipliers, unit slack.
    layout = dense_ip.layout_for(n, m, p, sizes=(64, 32, 128))
    full = dense_ip.solve_tiled(*dense_ip.tile_qp(*[a[0] for a in args], layout),
                                n_real=layout.n_real, p_real=layout.p_real, m=m, iterations=12)
    assert np.all(np.asarray(full.x[0][n:]) == 0.0)
    assert np.all(np.asarray(full.y[m:]) == 0.0)
    assert np.all(np.asarray(full.z[0][p:]) == 0.0) and np.all(np.asarray(full.s[0][p:]) == 1.0)
    # Tiles with the least padding (42 = 32 + 10, 72 = 64 + 8) vs one power-of-two tile each.
    args = [jnp.asarray(a, jnp.float64) for a in random_qps(42, 6, 72, 4, seed=6)]
    assert dense_ip.layout_for(42, 6, 72).n_tiles == (32, 16)
    assert dense_ip.layout_for(42, 6, 72).p_tiles == (64, 16)
    split = _dense(*args, iterations=12, tiling="split")
    pow2 = _dense(*args, iterations=12, tiling="pow2")
    np.testing.assert_allclose(np.asarray(split.x), np.asarray(pow2.x), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.asarray(split.z), np.asarray(pow2.z), rtol=1e-9, atol=1e-10)


@pytest.mark.slow
def test_pallas_interpret_matches_dense(random_qps):
  batch = [jnp.asarray(a, jnp.float32) for a in random_qps(42, 6, 72, 4, seed=7)]  # 2 × 2 tiles
  x_dense = np.asarray(_dense(*batch, iterations=10).x)
  x_grid = np.asarray(_dense(*batch, iterations=10, backend="pallas", interpret=True).x)
  np.testing.assert_allclose(x_grid, x_dense, atol=1e-5 * np.abs(x_dense).max())
  # The controller's path: `vmap` of the single-QP kernel (Pallas turns the batch into the grid).
  solve = jax.jit(jax.vmap(lambda *a: qplib.solve(qplib.QP(*a), 10, "pallas").x))
  x_vmap = np.asarray(solve(*batch))
  np.testing.assert_allclose(x_vmap, x_dense, atol=1e-5 * np.abs(x_dense).max())


@pytest.fixture(scope="module")
def wbc_cases(standing):
  """Perturbed standing states of h1_2 and bruce with a CoM push, one with a swing foot."""
  cases = []
  for name in ["h1_2", "bruce"]:
    r, _, _ = standing(name)
    cfg = controller.WBCConfig.for_robot(r)
    for seed in range(3):
      _, dyn, ref = standing(name, perturb=0.02, seed=seed)
      ref = ref._replace(dcm=ref.dcm + np.array([0.02, -0.01, 0.0]))
      if seed == 2:
        ref = ref._replace(stance=np.array([1.0, 0.0]))
      cases.append((name, cfg, dyn, ref))
  return cases


_control = jax.jit(controller.control, static_argnums=2)
_build = jax.jit(controller.build_qp, static_argnums=2)
_solve = jax.jit(qplib.solve, static_argnums=(1, 2))


@pytest.mark.slow
def test_float32_dense_matches_float64_on_wbc_qps(wbc_cases, cast):
  for name, cfg, dyn, ref in wbc_cases:
    dense = dataclasses.replace(cfg, qp_solver="dense")
    with jax.enable_x64(True):
      d64, r64 = cast(dyn, jnp.float64), cast(ref, jnp.float64)
      problem64, _ = _build(d64, r64, cfg)
      x64 = np.asarray(_solve(problem64, 40, "qpax").x)
      tau64 = np.asarray(controller.torques_from_solution(d64, cfg, jnp.asarray(x64)))
    d32, r32 = cast(dyn, jnp.float32), cast(ref, jnp.float32)
    tau32, diag = _control(d32, r32, dense)
    assert not bool(diag.fallback), name
    assert _rel(np.asarray(tau32), tau64) < 1e-3, name
    problem32, _ = _build(d32, r32, dense)
    sol = _solve(problem32, dense.iterations, "dense")
    assert _rel(np.asarray(sol.x), x64) < 1e-3, name
    assert float(sol.eq_residual) < 1e-4 and float(sol.ineq_violation) < 1e-4, name


def test_non_finite_input_is_flagged(random_qps):
  Q, q, A, b, G, h = [a[0] for a in random_qps(28, 6, 44, 1, seed=9)]
  for field, value in [("Q", np.nan), ("q", np.inf), ("G", np.nan), ("h", np.nan)]:
    qp = dict(Q=Q, q=q, A=A, b=b, G=G, h=h)
    qp[field] = qp[field].copy()
    qp[field].flat[0] = value
    sol = _solve(qplib.QP(*[jnp.asarray(qp[k], jnp.float32) for k in "Q q A b G h".split()]), 10,
                 "dense")
    assert not bool(sol.finite), field


@pytest.mark.slow
def test_a_non_finite_step_keeps_the_last_finite_iterate(random_qps):
  """A step that turns the iterate non-finite is not taken: with a matrix product that returns
  NaN once the Newton weights z/s pass 1e3 (the iteration's middle on this QP), the solve ends
  finite, on exactly the iterate of the last finite step."""
  Q, q, A, b, G, h = [jnp.asarray(a[0], jnp.float32) for a in random_qps(28, 6, 44, 1, seed=3)]
  layout = dense_ip.layout_for(28, 6, 44)
  tiles = dense_ip.tile_qp(Q, q, A, b, G, h, layout)

  def run(dot, iterations):
    fn = jax.jit(lambda *t: dense_ip.solve_tiled(*t, n_real=layout.n_real, p_real=layout.p_real,
                                                 m=layout.m, iterations=iterations, dot=dot))
    return np.asarray(dense_ip._untile(fn(*tiles), layout).x)

  def poisoned(a, b):
    return jnp.where(jnp.max(jnp.abs(a)) > 1e3, jnp.nan, dense_ip.xla_dot(a, b))

  iterations = 20
  x = run(poisoned, iterations)
  assert np.all(np.isfinite(x))
  assert not np.array_equal(x, run(dense_ip.xla_dot, iterations))  # the poison did act
  last = next((k for k in range(1, iterations) if np.array_equal(x, run(dense_ip.xla_dot, k))),
              None)
  assert last is not None and last > 1, last


@pytest.mark.slow
def test_controller_falls_back_with_dense(wbc_cases, cast):
  name, cfg, dyn, ref = wbc_cases[0]
  r = robots.load(name)
  dense = dataclasses.replace(cfg, qp_solver="dense")
  # A NaN state gives a non-finite QP: flagged, torques finite.
  bad = dyn.replace(qvel=np.full_like(np.asarray(dyn.qvel), np.nan))
  tau, diag = _control(cast(bad, jnp.float32), cast(ref, jnp.float32), dense)
  assert bool(diag.fallback) and np.all(np.isfinite(np.asarray(tau)))
  # An infeasible QP (tiny torque limits) gives a finite but violating x: rejected, not used.
  weak = dataclasses.replace(dense, torque_limits=tuple(1e-3 for _ in range(r.nu)))
  tau, diag = _control(cast(dyn, jnp.float32), cast(ref, jnp.float32), weak)
  assert bool(diag.fallback)
  assert np.all(np.isfinite(np.asarray(tau))) and np.all(np.abs(np.asarray(tau)) <= 1e-3 + 1e-9)


def test_unknown_solver_is_rejected(random_qps):
  r = robots.load("bruce")
  with pytest.raises(ValueError, match="qp_solver"):
    controller.WBCConfig.for_robot(r, qp_solver="cholesky")
  qp = qplib.QP(*[jnp.asarray(a[0], jnp.float32) for a in random_qps(28, 6, 44, 1)])
  with pytest.raises(ValueError, match="unknown QP solver"):
    qplib.solve(qp, 5, "cholesky")
  with pytest.raises(ValueError, match="backend"):
    dense_ip.solve_batched(*[jnp.asarray(a) for a in random_qps(28, 6, 44, 1)], iterations=5,
                           backend="cuda")


@pytest.mark.slow
def test_auto_solver_picks_the_kernel_only_for_float32_on_a_gpu(random_qps):
  assert qplib.resolve_solver("auto", jnp.float32, backend="gpu") == "pallas"
  assert qplib.resolve_solver("auto", jnp.float64, backend="gpu") == "qpax"
  assert qplib.resolve_solver("auto", jnp.float32, backend="cpu") == "dense"
  assert qplib.resolve_solver("auto", jnp.float64, backend="cpu") == "dense"
  assert qplib.resolve_solver("dense", jnp.float32, backend="gpu") == "dense"
  assert controller.WBCConfig.for_robot(robots.load("bruce")).qp_solver == "auto"
  # Here (a CPU) "auto" is the dense solver: the same numbers, and no LAPACK call.
  qp = qplib.QP(*[jnp.asarray(a[0], jnp.float32) for a in random_qps(28, 6, 44, 1, seed=4)])
  np.testing.assert_array_equal(np.asarray(_solve(qp, 12, "auto").x),
                                np.asarray(_solve(qp, 12, "dense").x))
  assert "lapack" not in _solve.lower(qp, 12, "auto").as_text()
  assert "lapack" in _solve.lower(qp, 12, "qpax").as_text()


@pytest.mark.slow
def test_walks_with_the_dense_solver():
  """Closed loop in C MuJoCo, h1_2 (2 × 2 tiles): same pass marks as tests/test_walk.py."""
  out = walk.walk("h1_2", "0.2,0,0", 2.5, "mujoco", wbc_overrides=dict(qp_solver="dense"))
  assert not out["fell"], out
  assert out["dcm_error_cm_mean"] < 3.0 and out["foot_error_cm_mean"] < 1.0, out
  assert out["qp_fallbacks"] == 0, out


@pytest.mark.slow
def test_float32_slack_floor_removes_the_error_floor_on_hard_walking_qps(monkeypatch):
  """The three H1-2 walking-state QPs (wrench model) whose float32 torques were the worst of 1,000
  with qpax's √ε floor on s and z (1.0e-3, 7.8e-4, 7.4e-4 against float64 qpax): with the float32
  floor `dense_ip.FLOAT32_FLOOR` the same 15 iterations come within 2e-4."""
  data = np.load(Path(__file__).parent / "data" / "h1_2_wrench_hard_qps.npz")

  def worst(floor):
    monkeypatch.setattr(dense_ip, "FLOAT32_FLOOR", floor)
    errs = []
    for k in range(3):
      qp = [jnp.asarray(data[f"{n}{k}"], jnp.float32) for n in ("Q", "q", "A", "b", "G", "h")]
      x = jax.jit(lambda *a: dense_ip.solve(*a, 15).x)(*qp)  # a fresh trace reads the floor
      tau = data[f"T{k}"] @ np.asarray(x, np.float64) + data[f"t0{k}"]
      errs.append(np.abs(tau - data[f"tau{k}"]).max() / np.abs(data[f"tau{k}"]).max())
    return max(errs)

  assert dense_ip.slack_floor(jnp.float64) == pytest.approx(np.finfo(np.float64).eps ** 0.5)
  default = dense_ip.slack_floor(jnp.float32)
  assert default < 1e-4
  assert worst(float(np.finfo(np.float32).eps) ** 0.5) > 5e-4
  assert worst(default) < 2e-4
