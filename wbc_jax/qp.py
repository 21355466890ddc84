"""The whole-body QP: tasks, limits, and a fixed-iteration `qpax` solve.

Decision variables (fixed size for every contact state):

    x = [q̈ (nv), f̃ (n_contacts * 3)],   f = f_scale · f̃,

where f are the world-frame contact forces at the contact points, scaled by `f_scale` (the robot's
weight) so that both blocks of x are O(1) and the float32 KKT system stays well conditioned.
Joint torques are eliminated: τ = S (M q̈ + h − Jᵀ f), with S selecting the actuated rows.

Equalities (the floating-base rows of M q̈ + h = Sᵀ τ + Jᵀ f):

    M_base q̈ − J_base ᵀ f = −h_base.

Inequalities (G x ≤ g), for every contact point c with stance flag s_c ∈ {0, 1}:

    ±f_x − μ̂ f_z ≤ 0,  ±f_y − μ̂ f_z ≤ 0      (linearized friction cone, μ̂ = μ/√2, inner pyramid)
    −f_z ≤ −s_c f_min,   f_z ≤ s_c f_max        (unilateral; zero force in swing)
    ±(M_act q̈ − J_actᵀ f) ≤ τ_max ∓ h_act      (joint torque limits)

A swing foot keeps its rows with zero-force bounds, so shapes never change under `vmap`.

Cost: Σ_i w_i ‖A_i x − b_i‖² + regularization, built from `Objective`s (mink style: each task
returns its Hessian and gradient, `build_qp` stacks them).

Solvers (`solve`): qpax's explicit PDIP, or `wbc_jax.dense_ip`'s fused fixed-iteration Mehrotra
solver with sweep-operator inverses, stabilized for float32, in XLA ("dense", the default on a CPU)
or as one Pallas kernel ("pallas", the default for float32 on a GPU).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import qpax

from wbc_jax import dense_ip

SOLVERS = ("auto", "qpax", "dense", "pallas")


def resolve_solver(solver: str, dtype=jnp.float32, backend: str | None = None) -> str:
  """The solver "auto" stands for:

  * on a GPU, the fused kernel ("pallas") for float32, faster than qpax (docs/results.md, "The
    fused kernel against qpax"), and "qpax" in other precisions (the kernel is float32);
  * on a CPU, "dense": the same Mehrotra iteration as qpax, in XLA. In float32 it is about an
    order of magnitude more accurate than qpax, whose √ε slack floor caps it
    (`dense_ip.slack_floor`; docs/results.md, "The slack floor"), for a fraction of a millisecond
    more per single solve. It also
    calls no LAPACK: jaxlib's CPU LAPACK kernels (qpax's Cholesky and triangular solves) split a
    large batch over the host thread pool and block a pool thread meanwhile, so two such batches
    at once (the env's base and oracle QPs) can deadlock a small pool (seen on 2 cores with
    batches of 32-64, jaxlib 0.10.2).

  Other names are returned as given."""
  if solver != "auto":
    return solver
  backend = backend or jax.default_backend()
  if backend == "gpu":
    return "pallas" if jnp.dtype(dtype) == jnp.float32 else "qpax"
  return "dense"


class Objective(NamedTuple):
  """Quadratic cost ½ xᵀ H x + cᵀ x."""

  H: jax.Array  # (n, n)
  c: jax.Array  # (n,)

  def __add__(self, other):  # noqa: D105
    return Objective(self.H + other.H, self.c + other.c)


class Constraint(NamedTuple):
  """Linear constraint block: G x ≤ h (inequality) or A x = b (equality)."""

  G: jax.Array  # (p, n)
  h: jax.Array  # (p,)


class QP(NamedTuple):
  """A QP in qpax's form: min ½xᵀQx + qᵀx  s.t.  A x = b,  G x ≤ h."""

  Q: jax.Array
  q: jax.Array
  A: jax.Array
  b: jax.Array
  G: jax.Array
  h: jax.Array


def least_squares(A: jax.Array, b: jax.Array, weight) -> Objective:
  """Task ‖A x − b‖²_W as an Objective (factor 2 absorbed: H = 2 AᵀWA, c = −2 AᵀWb).

  Args:
    A: (k, n) task Jacobian in the decision variables.
    b: (k,) task target.
    weight: scalar or (k,) row weights.
  """
  w = jnp.broadcast_to(jnp.asarray(weight, A.dtype), b.shape)
  Aw = A * w[:, None]
  return Objective(2.0 * A.T @ Aw, -2.0 * Aw.T @ b)


def regularization(weights: jax.Array) -> Objective:
  """Diagonal Tikhonov term Σ w_i x_i² (keeps Q positive definite). weights: (n,)."""
  return Objective(2.0 * jnp.diag(weights), jnp.zeros_like(weights))


def friction_and_normal_limits(n_contacts: int, nv: int, mu: jax.Array, stance: jax.Array,
                               f_min: jax.Array, f_max: jax.Array) -> Constraint:
  """Friction pyramid and unilateral normal-force rows, 6 per contact point (in f̃ units).

  Args:
    n_contacts: total contact points (both feet).
    nv: dofs (q̈ block width).
    mu: () or (n_contacts,) friction coefficients.
    stance: (n_contacts,) 1.0 where the point may carry load, 0.0 in swing.
    f_min, f_max: () normal force bounds per point in stance (f̃ units).
  """
  mu_hat = jnp.broadcast_to(mu, (n_contacts,)) / jnp.sqrt(2.0)
  rows = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0],
                    [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], dtype=stance.dtype)
  # Per contact, (6, 3) block: friction rows get −μ̂ on f_z.
  blocks = jnp.broadcast_to(rows, (n_contacts, 6, 3))
  fz_coef = jnp.stack([-mu_hat, -mu_hat, -mu_hat, -mu_hat,
                       jnp.zeros_like(mu_hat), jnp.zeros_like(mu_hat)], axis=1)
  blocks = blocks.at[:, :, 2].add(fz_coef)
  eye = jnp.eye(n_contacts, dtype=stance.dtype)
  G_f = jnp.einsum("ij,iab->iajb", eye, blocks).reshape(n_contacts * 6, n_contacts * 3)
  G = jnp.concatenate([jnp.zeros((n_contacts * 6, nv), stance.dtype), G_f], axis=1)
  zeros = jnp.zeros_like(stance)
  h = jnp.stack([zeros, zeros, zeros, zeros, -stance * f_min, stance * f_max], axis=1).ravel()
  return Constraint(G, h)


def contact_wrench_cone(nv: int, mu: jax.Array, half_x: jax.Array, half_y: jax.Array,
                        stance: jax.Array, fz_min: jax.Array, fz_max: jax.Array,
                        torque_scale: jax.Array | None = None) -> Constraint:
  """Contact wrench cone of rectangular feet, 18 rows per foot (in f̃ units).

  Each foot's variables are its wrench w = (f_x, f_y, f_z, τ_x, τ_y, τ_z) at the centre of its
  support rectangle (half-lengths X along the sole's x axis, Y along y), in the sole's frame. The
  wrench is one that four corner forces inside the friction pyramids |f_x|, |f_y| ≤ μ f_z can
  exert, exactly when (Caron, Pham and Nakamura, "Stability of surface contacts for humanoid
  robots: closed-form formulae of the contact wrench cone for rectangular support areas",
  ICRA 2015, eqs. 13-16):

      |f_x| ≤ μ f_z,  |f_y| ≤ μ f_z,  |τ_x| ≤ Y f_z,  |τ_y| ≤ X f_z,
      τ_min ≤ τ_z ≤ τ_max,
      τ_min = −μ(X + Y) f_z + |Y f_x − μ τ_x| + |X f_y − μ τ_y|,
      τ_max = +μ(X + Y) f_z − |Y f_x + μ τ_x| − |X f_y + μ τ_y|,

  with τ = Σ r_i × f_i about the centre; each absolute value expands into two linear rows (16
  rows). Two more bound the normal force: f_min ≤ f_z ≤ f_max in stance, f_z ≤ 0 in swing, which
  with the cone forces the whole swing wrench to 0. A line foot (Y = 0) gets τ_x = 0.

  Args:
    nv: dofs (q̈ block width).
    mu: (2,) friction coefficients of the feet's pyramids.
    half_x, half_y: (2,) half-lengths of each support rectangle (m; torques in f̃·m units).
    stance: (2,) 1.0 where the foot may carry load, 0.0 in swing.
    fz_min, fz_max: () normal force bounds per stance foot (f̃ units).
    torque_scale: optional (2,) lengths L: the torque variables are τ / L (default 1), so that
      they are of the size of the forces in the QP.
  """
  dtype = stance.dtype
  blocks = []
  for f in range(2):
    m, X, Y = mu[f], half_x[f], half_y[f]
    z = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    rows = [
        [one, z, -m, z, z, z], [-one, z, -m, z, z, z],
        [z, one, -m, z, z, z], [z, -one, -m, z, z, z],
        [z, z, -Y, one, z, z], [z, z, -Y, -one, z, z],
        [z, z, -X, z, one, z], [z, z, -X, z, -one, z],
    ]
    for s1 in (1.0, -1.0):
      for s2 in (1.0, -1.0):
        # τ_z ≥ τ_min:  s1 (Y f_x − μ τ_x) + s2 (X f_y − μ τ_y) − μ(X+Y) f_z − τ_z ≤ 0
        rows.append([s1 * Y, s2 * X, -m * (X + Y), -s1 * m, -s2 * m, -one])
        # τ_z ≤ τ_max:  s1 (Y f_x + μ τ_x) + s2 (X f_y + μ τ_y) − μ(X+Y) f_z + τ_z ≤ 0
        rows.append([s1 * Y, s2 * X, -m * (X + Y), s1 * m, s2 * m, one])
    rows += [[z, z, -one, z, z, z], [z, z, one, z, z, z]]
    block = jnp.stack([jnp.stack([jnp.asarray(v, dtype) for v in r]) for r in rows])
    if torque_scale is not None:
      block = block.at[:, 3:].multiply(torque_scale[f])
    blocks.append(block)
  G = jnp.concatenate([jnp.zeros((36, nv), dtype), jax.scipy.linalg.block_diag(*blocks)], axis=1)
  h = jnp.concatenate([jnp.concatenate([jnp.zeros((16,), dtype),
                                        jnp.stack([-stance[f] * fz_min, stance[f] * fz_max])])
                       for f in range(2)])
  return Constraint(G, h)


def torque_limits(M_act: jax.Array, JT_act: jax.Array, h_act: jax.Array,
                  tau_max: jax.Array) -> Constraint:
  """±τ ≤ τ_max with τ = M_act q̈ − JT_act f̃ + h_act.

  Args:
    M_act: (nu, nv) actuated rows of M.
    JT_act: (nu, 3 n_contacts) actuated rows of Jᵀ, already multiplied by f_scale.
    h_act: (nu,) actuated rows of the bias (and passive) forces.
    tau_max: (nu,) torque limits.
  """
  T = jnp.concatenate([M_act, -JT_act], axis=1)
  return Constraint(jnp.concatenate([T, -T], axis=0),
                    jnp.concatenate([tau_max - h_act, tau_max + h_act]))


def stack(objectives, inequalities, equality: Constraint) -> QP:
  cost = objectives[0]
  for o in objectives[1:]:
    cost = cost + o
  G = jnp.concatenate([c.G for c in inequalities], axis=0)
  h = jnp.concatenate([c.h for c in inequalities], axis=0)
  return QP(cost.H, cost.c, equality.G, equality.h, G, h)


class Solution(NamedTuple):
  """A fixed-iteration solve and what it is judged by (`wbc_jax.controller.rejection`)."""

  x: jax.Array  # (n,)
  eq_residual: jax.Array  # () ‖A x − b‖∞
  ineq_violation: jax.Array  # () max(G x − h, 0)
  finite: jax.Array  # () bool
  gap: jax.Array  # () complementarity of the last iterate, mean(s ∘ z) / max diag Q


def solve(qp: QP, iterations: int, solver: str = "auto") -> Solution:
  """Solves `qp` with a primal-dual interior point for exactly `iterations` steps.

  The convergence flag is not used: in float32 qpax's is almost never set at this size even when the
  solution is accurate, so the budget is fixed (a tolerance of 0 never stops the loop early) and the
  solve is judged by its residuals and its complementarity instead (`Solution`). Under `vmap` all
  lanes then do the same work. "dense" and "pallas" solve it stabilized (`dense_ip`, module
  docstring); "qpax" runs its own iteration on the QP as given.

  Args:
    qp: one QP (unbatched; `vmap` this function for a batch).
    iterations: fixed number of interior point steps.
    solver: "auto" (`resolve_solver`: "pallas" for float32 on a GPU, "qpax" for float64
      there, "dense" on a CPU), "qpax"
      (`qpax.solve_qp`, Cholesky-based), "dense" (`dense_ip.solve`: the same
      Mehrotra iteration with explicit sweep inverses, in XLA) or "pallas" (`dense_ip.solve_pallas`:
      that iteration as one fused Pallas Triton kernel). "pallas" is for batched solves: under
      `vmap` Pallas turns the batch into the kernel's grid (one launch, one QP per program); alone
      it runs one program. Off a GPU it runs in Pallas' interpret mode.

  Raises:
    ValueError: for an unknown `solver`.
  """
  solver = resolve_solver(solver, qp.Q.dtype)
  if solver == "qpax":
    x, s, z, *_ = qpax.solve_qp(qp.Q, qp.q, qp.A, qp.b, qp.G, qp.h, solver_tol=0.0,
                                max_iter=iterations)
  elif solver == "dense":
    x, s, z, _ = dense_ip.solve(*qp, iterations)
  elif solver == "pallas":
    x, s, z, _ = dense_ip.solve_pallas(*qp, iterations)
  else:
    raise ValueError(f"unknown QP solver {solver!r}; expected one of {SOLVERS}")
  return solution(qp, x, s, z)


def solution(qp: QP, x: jax.Array, s: jax.Array, z: jax.Array) -> Solution:
  """The `Solution` of x (n,) for `qp`, with the interior point's slacks s and multipliers z (p,)."""
  eq = jnp.max(jnp.abs(qp.A @ x - qp.b))
  ineq = jnp.max(jnp.maximum(qp.G @ x - qp.h, 0.0))
  curvature = jnp.maximum(jnp.max(jnp.diagonal(qp.Q)), jnp.finfo(qp.Q.dtype).tiny)
  gap = jnp.mean(s * z) / curvature
  return Solution(x, eq, ineq, jnp.all(jnp.isfinite(x)), gap)
