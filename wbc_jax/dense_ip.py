"""A fused, fixed-iteration, batched primal-dual interior point QP solver.

Solves, for every QP of a batch,

    min ½ xᵀQx + qᵀx   s.t.   A x = b,   G x ≤ h          (x ∈ ℝⁿ, A: m × n, G: p × n)

with exactly `iterations` steps of Mehrotra's predictor-corrector primal-dual interior point method
(the same iteration as qpax's explicit PDIP). With slacks s and multipliers z ≥ 0, y, each step
linearizes the KKT conditions

    r1 = Q x + q + Aᵀy + Gᵀz,   r2 = s ∘ z,   r3 = G x + s − h,   r4 = A x − b

and solves the Newton system for (dx, ds, dz, dy) twice: once for the affine (predictor) direction,
once more with the centering-corrector term σμ − ds_a ∘ dz_a added to the complementarity row, with
μ = sᵀz / p and σ = ((s + α_a ds_a)ᵀ(z + α_a dz_a) / sᵀz)³. Eliminating ds and dz leaves

    [H  Aᵀ] [dx]   [p1]         H  = Q + Gᵀ diag(z/s) G,
    [A  0 ] [dy] = [v4],        p1 = v1 + Gᵀ((z ∘ v3 − v2) / s),

which is solved through the Schur complement on the equalities:

    F = A H⁻¹ Aᵀ,   dy = F⁻¹ (A H⁻¹ p1 − v4),   dx = H⁻¹ (p1 − Aᵀ dy),
    ds = v3 − G dx,   dz = (v2 − z ∘ ds) / s.

The step is 0.99 × the largest α ≤ 1 that keeps s, z > 0; s and z are floored at the start of every
step, so that the float32 weights z/s stay bounded: at √ε in float64 (as qpax does), and at 3e-5
in float32, where √ε (3.5e-4) would cap the solution's accuracy (`slack_floor`).

Stabilization (`stabilize=True`, the default) makes the iteration hold up in float32 on QPs whose
tasks ask for more than the contacts or the torque limits allow, where the multipliers are large
while some directions of Q (a contact force's, regularized by `w_force` alone) are nearly flat:

* Equilibration. The iteration runs on the QP with cost c (½xᵀQx + qᵀx), c = 1 / max diag Q: the
  same x, multipliers scaled by c (mapped back at the end), and z floored at c × the floor, so that
  the floor keeps its meaning in the given QP's units. With Q's diagonal at 1 the initial point
  (below), which weighs the constraints against Q, starts at the multipliers' scale, and the fixed
  budget converges on those QPs (in float64 too).
* Augmented Newton matrix. Every Newton system is solved as the equivalent

      [H + ρ AᵀA  Aᵀ] [dx]   [p1 + ρ Aᵀv4]
      [A          0 ] [dy] = [v4         ],     ρ = `AUGMENTATION` / max diag AᵀA (units of c Q),

  which has the same solution (A dx = v4). Without it, large weights z/s at the slack floor make
  rounding H to float32 erase its flat directions, and the Newton steps, and so the solution, go
  wrong, with equality residuals that more iterations do not remove; ρ AᵀA stiffens every
  direction that moves the floating base's wrench. It enters the Newton matrix only: added to the
  cost it would round the QP itself, and cost the flat directions (internal contact forces) their
  accuracy.
* Pivot floor. The sweeps that invert H and F take each pivot's magnitude, at least
  `PIVOT_FLOOR` (1e-6 in float32) times its diagonal entry: with weights z/s up to 1e8 / 3e-5, a
  Schur complement of H can fall below float32's cancellation error, and its reciprocal then
  overflows the Newton step.
* Hold. Near convergence (μ < `MU_HOLD`) a step that raises μ more than `MU_GROWTH`-fold comes from
  a float32 Newton direction gone wrong; only `HOLD_STEP` of it is taken, which moves the iterate
  (the iterate kept in place would give the same step at every later iteration).
* Cap. z is capped at `MULTIPLIER_CAP`: on an infeasible QP it grows until float32 overflows, and
  the result is NaN; capped, the iterate stays finite and shows what the QP violates.

* Finite. A step that leaves x or y non-finite (a float32 Newton system gone singular; the kernel
  rounds differently from XLA, with FMA contraction and Triton's approximate division,
  `div.full.f32`, up to 2 ulp off) is not taken: from there every later step would stay
  non-finite. The iteration is deterministic, so every later step repeats it, and the solve
  returns the last finite iterate, whose residuals the caller's acceptance test (`wbc_jax.qp`)
  judges as it does any other's. A non-finite s or z is not a reason to stop: the next step's
  floor (NaN -> the floor, in XLA as in the kernel, whose `maximum` is Triton's maxnum) and cap
  bring it back. Non-finite QP data still give a non-finite x (the initial point is not finite).

`stabilize=False` runs qpax's iteration on the QP as given.

Why this form: qpax on a GPU spends each iteration in dozens of small batched cuSolver/cuBLAS
Cholesky and triangular-solve launches. Here every operation is one a Pallas Triton kernel can
express, so a whole solve — all iterations — is ONE kernel launch with one QP per program, the data
staying in registers/shared memory:

* H and F are inverted explicitly with the in-place Gauss-Jordan sweep operator
  (`sweep_inverse_tiled`), a `fori_loop` over the pivots whose column is read with masked
  reductions — no factorization routine, no dynamic indexing, no gather/scatter;
* every linear solve is then a matrix-vector product written as broadcast-multiply-sum;
* the matrix-matrix products per step (Gᵀ diag(w) G, A H⁻¹, (A H⁻¹) Aᵀ) go through an injectable
  `dot` (`jnp.dot` at HIGHEST precision in the XLA path, Pallas' Triton `dot` with TF32 off in the
  kernel).

Triton wants power-of-two block shapes (and every `dot` operand dimension ≥ 16), so the QP is
zero-padded, and cut into power-of-two tiles: with `tiling="split"` (default) the n variables are
split into column tiles and the p inequalities into row tiles with the least padding (42 variables
-> 32 + 16, 72 inequalities -> 64 + 16); with "pow2" each is one tile of the next power of two
(64 and 128), and the sweep's rank-1 updates cover 64 × 64 entries instead of 48 × 48. The
m equalities are one tile of M ≥ 16 rows. The padding is exact: padded variables have Q = 1 on the
diagonal and zero q, A and G columns, so they stay at 0; padded inequality rows (0·x ≤ 1) are masked
to s = 1, z = 0 with zero steps and do not enter μ, σ or the step length; padded equality rows
(0 = 0) get 1 on the diagonal of F, so their multiplier is exactly 0.

Entry points: `solve_tiled` (one tiled QP; the function the kernel runs), `solve` (one unpadded
QP, XLA; `vmap` it), `solve_pallas` (one unpadded QP through a grid-less `pallas_call`; `vmap` adds
the grid) and `solve_batched` (a batch, backend "jax" or "pallas"). `benchmarks/dense_ip_sass.py`
measures the kernel's static cost without a GPU.
"""

from __future__ import annotations

import functools
import itertools
import operator
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np

M_PAD = 16  # padded number of equality rows (Triton's minimum dot dimension)
NUM_WARPS = 4  # Triton warps per program (one QP); see benchmarks/dense_ip_sass.py


class Result(NamedTuple):
  """Primal-dual iterate after the last step (unpadded, except `solve_tiled`'s padded tiles)."""

  x: jax.Array  # (..., n)
  s: jax.Array  # (..., p) slacks of G x ≤ h
  z: jax.Array  # (..., p) inequality multipliers
  y: jax.Array  # (..., m) equality multipliers


def _next_pow2(k: int, minimum: int = 16) -> int:
  size = minimum
  while size < k:
    size *= 2
  return size


def xla_dot(a: jax.Array, b: jax.Array) -> jax.Array:
  """Matrix product in full float32 (no TF32/bf16 passes): the XLA path's `dot`."""
  return jnp.dot(a, b, precision=lax.Precision.HIGHEST)


def pallas_dot(a: jax.Array, b: jax.Array) -> jax.Array:
  """Matrix product inside a Pallas Triton kernel, IEEE float32 (TF32 off)."""
  from jax.experimental.pallas import triton as plt
  return plt.dot(a, b, allow_tf32=False)


def _mv(A: jax.Array, x: jax.Array) -> jax.Array:
  """A x as broadcast-multiply-sum. A: (r, c), x: (c,) -> (r,)."""
  return jnp.sum(A * x[None, :], axis=1)


def _mtv(A: jax.Array, x: jax.Array) -> jax.Array:
  """Aᵀ x as broadcast-multiply-sum. A: (r, c), x: (r,) -> (c,)."""
  return jnp.sum(A * x[:, None], axis=0)


def _iota(shape, dim):
  return lax.broadcasted_iota(jnp.int32, shape, dim)


def sweep_inverse_tiled(S, reals, floor: float | None = None):
  """Inverse of a symmetric positive definite matrix, given in tiles, by the Gauss-Jordan sweep.

  Sweeping pivot k maps S to S̃ with

      S̃_kk = −1/d,   S̃_ik = S̃_ki = S_ik / d,   S̃_ij = S_ij − S_ik S_kj / d   (d = S_kk),

  and sweeping every pivot leaves −S⁻¹. Each tile's pivots are a `fori_loop` with a static trip
  count (its real size). Pivot k's column is read with masked reductions over an iota (down the
  tiles above and on the diagonal, along the row in the tiles right of it: S is symmetric and only
  its upper tiles are kept and updated), the update is a rank-1 FMA, and `where` sets row/column k,
  so the routine lowers to Triton (no dynamic indexing). No pivoting: the pivots of an SPD matrix
  are its Schur complements, > 0 (against rounding: their magnitude, at least `floor` of their
  diagonal). The tiles only cut the padding (42 = 32 + 10 real of 32 + 16
  rather than of 64); the arithmetic is that of the plain sweep.

  Args:
    S: K × K nested sequence of tiles; S[i][j] (t_i, t_j) for i ≤ j is read, S[i][j] for i > j
      ignored (may be None). Padded rows and columns are zero, except 1 on the diagonal of the
      diagonal tiles' padding.
    reals: (K,) real pivots per tile (Python ints); the padding sits at the end of each tile.
    floor: each pivot is replaced by its magnitude, at least `floor` × |its diagonal entry before
      the sweep| (None: `pivot_floor` of the dtype; 0: off).

  Returns:
    K × K nested tuple: the upper tiles of S⁻¹ (identity on the padding), None below.
  """
  K = len(S)
  S = [[S[i][j] if i <= j else None for j in range(K)] for i in range(K)]
  floor = pivot_floor(S[0][0].dtype) if floor is None else float(floor)
  for c in range(K):
    t = S[c][c].shape[0]
    rows, cols = _iota((t, t), 0), _iota((t, t), 1)
    # The padding is never swept; flipping its sign makes the final negation return it as +1.
    S[c][c] = jnp.where((rows == cols) & (rows >= reals[c]), -S[c][c], S[c][c])

  # |S_kk| before any sweep, per tile: a pivot is floored at `floor` times it.
  diag0 = [jnp.abs(jnp.sum(jnp.where(_iota(S[c][c].shape, 0) == _iota(S[c][c].shape, 1),
                                     S[c][c], 0.0), axis=1)) for c in range(K)]
  for c in range(K):
    idx = _iota((S[c][c].shape[0],), 0)

    def pivot(k, S, c=c, idx=idx):
      ek = idx == k
      # Entries of column k (= row k) in each tile row i: from S[i][c] (i ≤ c) or S[c][i] (i > c).
      col = [jnp.sum(jnp.where(ek[None, :], S[i][c], 0.0), axis=1) if i <= c
             else jnp.sum(jnp.where(ek[:, None], S[c][i], 0.0), axis=0) for i in range(K)]
      d = jnp.sum(jnp.where(ek, col[c], 0.0))  # S[k, k]
      if floor > 0:  # |d|, at least `floor` of its diagonal (NaN: the floor)
        d = _floor(jnp.abs(d), floor * jnp.sum(jnp.where(ek, diag0[c], 0.0)))
      dinv = 1.0 / d
      u = [ci * dinv for ci in col]
      v = [jnp.where(ek, -dinv, ui) if i == c else ui for i, ui in enumerate(u)]  # new row/col k
      S = [[S[i][j] - u[i][:, None] * col[j][None, :] if i <= j else None for j in range(K)]
           for i in range(K)]
      for j in range(c, K):  # row k
        S[c][j] = jnp.where(ek[:, None], v[j][None, :], S[c][j])
      for i in range(c + 1):  # column k
        S[i][c] = jnp.where(ek[None, :], v[i][:, None], S[i][c])
      return S

    S = lax.fori_loop(0, reals[c], pivot, S)
  return tuple(tuple(-S[i][j] if i <= j else None for j in range(K)) for i in range(K))


def sweep_inverse(S: jax.Array, n: int, floor: float | None = None) -> jax.Array:
  """S⁻¹ of one SPD (K, K) tile by `sweep_inverse_tiled` (`floor` as there).

  Rows and columns ≥ n are padding (zero, 1 on the diagonal); the n real pivots are swept.
  """
  return sweep_inverse_tiled(((S,),), (n,), floor)[0][0]


def _floor(v: jax.Array, lo) -> jax.Array:
  """max(v, lo), with NaN -> lo: the kernel's `maximum` (Triton's maxnum) already returns lo
  for a NaN, XLA's returns NaN; written out, both backends do the same."""
  return jnp.where(v > lo, v, lo)


def _cap(v: jax.Array, hi) -> jax.Array:
  """min(v, hi) for v that is not NaN (`_floor` first)."""
  return jnp.where(v < hi, v, hi)


def _step_length(v: jax.Array, dv: jax.Array) -> jax.Array:
  """Largest α ≤ 1 with v + α dv ≥ 0 (v > 0)."""
  neg = dv < 0
  ratio = -v / jnp.where(neg, dv, -1.0)
  return jnp.minimum(1.0, jnp.min(jnp.where(neg, ratio, 1.0)))


def _sum(terms):
  return functools.reduce(operator.add, terms)


def _tmap(f, *tiles):
  """f applied tile by tile."""
  return tuple(f(*args) for args in zip(*tiles))


def _bmv(M, x):
  """Tiled M x: M[i][j] (r_i, c_j), x[j] (c_j,) -> (r_i,) per i."""
  return tuple(_sum(_mv(Mij, xj) for Mij, xj in zip(Mi, x)) for Mi in M)


def _bmtv(M, y):
  """Tiled Mᵀ y: M[i][j] (r_i, c_j), y[i] (r_i,) -> (c_j,) per j."""
  return tuple(_sum(_mtv(M[i][j], y[i]) for i in range(len(M))) for j in range(len(M[0])))


def _qmv(Q, x):
  """Q x for a symmetric Q given by its upper tiles (Q[i][j] for i ≤ j, None below)."""
  K = len(Q)
  return tuple(_sum([_mv(Q[i][j], x[j]) for j in range(i, K)]
                    + [_mtv(Q[j][i], x[j]) for j in range(i)]) for i in range(K))


# s and z are floored at the start of every step so that the weights z/s (and with them H's
# condition) stay bounded. qpax floors at √ε; in float32 that is 3.5e-4, and it is what limits the
# float32 solution's accuracy on the WBC's QPs: at 15 iterations the torques' max relative error
# against float64 is 1.02e-3 with √ε and 8.5e-5 with 3e-5 (H1-2, 1,000 states). The value is
# empirical: floors of 1e-4 and 1e-5 both let some of Bruce's solves go astray (4.8e-3 to 4.4e-2).
# Measured on walking states of all three robots (docs/results.md, "The slack floor").
FLOAT32_FLOOR = 3e-5


# A sweep pivot (a Schur complement of an SPD matrix, > 0 in exact arithmetic) is taken as its
# magnitude, at least this fraction of its diagonal entry before the sweep, in float32 (scaled by
# the machine epsilon in other precisions), as in Gill, Murray and Wright's modified Cholesky:
# there float32 has lost the pivot to cancellation, and 1/pivot blows up. A negative pivot keeps
# its magnitude rather than the floor: on a badly scaled matrix (an infeasible QP's first Newton
# matrix, `tests/test_wbc.py`) a lost pivot can be large and negative, and 1/floor would blow the
# remaining pivots up in turn. On Bruce's GPU soak the floor (in a first form that floored a
# negative pivot too) removed the non-finite solves (docs/results.md, "QP fallbacks by reason");
# on 1,000 walking states per robot, floors up to 1e-6 leave every solve as it was (1e-5 does
# not). 0: off.
PIVOT_FLOOR = 1e-6


def pivot_floor(dtype) -> float:
  """`PIVOT_FLOOR` in float32, scaled by ε(dtype) / ε(float32) in other precisions."""
  eps = float(jnp.finfo(dtype).eps)
  return float(PIVOT_FLOOR) * eps / float(jnp.finfo(jnp.float32).eps)

# ρ max diag AᵀA of the augmented Newton matrix, in units of max diag Q (module docstring). Chosen
# on whole-body QPs of randomized rollouts at β = 1 against float64: a tenth of it leaves more of
# the hard QPs inaccurate, and so does ten times it.
AUGMENTATION = 30.0
# Near convergence (μ below MU_HOLD, in the equilibrated QP's units) a step that raises μ more than
# MU_GROWTH-fold is not taken (module docstring, "Hold").
MU_HOLD = 1e-2
MU_GROWTH = 3.0
# A held step is replaced by this fraction of it: the iterate moves off the point whose direction
# went wrong. Kept in place, it would stay there for good, since the same point gives the same
# direction at every later iteration (one of tests/test_qp_acceptance.py's Bruce QPs stopped at a
# gap of 1.7e-3 and 8e-3 of the torques that way; with a tenth of the step, 8e-6).
HOLD_STEP = 0.1
# The cap of z (module docstring, "Cap"), in the equilibrated QP's units, in which the multipliers
# of feasible whole-body QPs stay orders of magnitude below it.
MULTIPLIER_CAP = 1e8


def slack_floor(dtype) -> float:
  """The floor of s and z at each step: `FLOAT32_FLOOR` in float32, √ε in other precisions."""
  if jnp.dtype(dtype) == jnp.float32:
    return float(FLOAT32_FLOOR)
  return float(jnp.finfo(dtype).eps) ** 0.5


def solve_tiled(Q, q, A, b, G, h, *, n_real, p_real, m: int, iterations: int,
                dot: Callable[[jax.Array, jax.Array], jax.Array] = xla_dot,
                stabilize: bool = True) -> Result:
  """One padded QP in tiles, `iterations` Mehrotra predictor-corrector steps (module docstring).

  Written only with operations that Pallas' Triton backend lowers (elementwise ops, `where`,
  reductions, iota, `fori_loop` with a static trip count, transposes and `dot`), so the same
  function runs under `jax.vmap` in XLA and inside one `pallas_call` program. The variables are
  split into column tiles c (sizes t_c, powers of two ≥ 16) and the inequalities into row tiles r,
  so that 42 variables cost 32 + 16 rather than 64; one tile each is plain power-of-two padding.

  Args:
    Q: upper tiles of the (symmetric positive definite) Hessian: Q[c][d] (t_c, t_d) for c ≤ d,
      None for c > d; padded entries zero except 1 on the diagonal.
    q: tiles q[c] (t_c,), zero on padding.
    A: column tiles A[c] (M, t_c) of the equalities (zero padded rows/columns); b: (M,).
    G: tiles G[r][c] (P_r, t_c) (zero padded rows/columns); h: tiles h[r] (P_r,), 1 on padding.
    n_real: real variables per column tile; p_real: real inequality rows per row tile; m: real
      equalities (all Python ints; padding at the end of each tile).
    iterations: fixed number of interior point steps (Python int; no early exit).
    dot: matrix product for the matrix-matrix products.
    stabilize: equilibrate, augment the Newton matrix, floor the sweeps' pivots, hold diverging
      steps, cap z and keep the last finite iterate (module docstring); False runs qpax's
      iteration on the QP as given.

  Returns:
    `Result` with tuples of padded tiles x[c], s[r], z[r], and y (M,), the multipliers of the QP
    as given. Non-finite inputs give non-finite x.
  """
  nc, nr = len(q), len(h)
  M = b.shape[0]
  dtype = b.dtype
  p = sum(p_real)
  real = tuple(_iota((hr.shape[0],), 0) < pr for hr, pr in zip(h, p_real))  # not padding
  eq_pad = (_iota((M, M), 0) == _iota((M, M), 1)) & (_iota((M, M), 0) >= m)
  At = tuple(a.T for a in A)
  if stabilize:
    Q, q, scale, AtA = _equilibrate(Q, q, A, At, n_real, dot)
  else:
    scale, AtA = jnp.ones((), dtype), None
  floor = slack_floor(dtype)
  z_floor = floor * scale  # the floor of z in the given problem's units
  z_max = MULTIPLIER_CAP if stabilize else jnp.inf
  pivots = pivot_floor(dtype) if stabilize else 0.0  # the sweeps' pivot floor
  floor_s = lambda v: _floor(v, floor)  # what every step does to s and z first
  clamp_z = lambda v: _cap(_floor(v, z_floor), z_max)

  def hessian(w):
    """Upper tiles of Q + Gᵀ diag(w) G (+ ρ AᵀA, stabilized; w = None: Q + GᵀG)."""
    H = [[None] * nc for _ in range(nc)]
    for c in range(nc):
      for d in range(c, nc):
        terms = [dot(G[r][c].T if w is None else G[r][c].T * w[r][None, :], G[r][d])
                 for r in range(nr)]
        if w is not None and AtA is not None:
          terms.append(AtA[c][d])
        H[c][d] = Q[c][d] + _sum(terms)
    return H

  def schur(H):
    """H⁻¹, A H⁻¹ and F⁻¹ = (A H⁻¹ Aᵀ + I_pad)⁻¹."""
    Hinv = sweep_inverse_tiled(H, n_real, pivots)
    AHinv = tuple(_sum(dot(A[c], Hinv[c][d] if c <= d else Hinv[d][c].T) for c in range(nc))
                  for d in range(nc))
    F = _sum(dot(AHinv[d], At[d]) for d in range(nc))
    F = jnp.where(eq_pad, 1.0, F)
    return Hinv, AHinv, sweep_inverse(F, m, pivots)

  def a_mv(x):  # A x
    return _sum(_mv(Ac, xc) for Ac, xc in zip(A, x))

  def a_mtv(y):  # Aᵀ y
    return tuple(_mtv(Ac, y) for Ac in A)

  def ah_mv(AHinv, x):  # A H⁻¹ x
    return _sum(_mv(a, xc) for a, xc in zip(AHinv, x))

  def masked_max(v):
    return functools.reduce(jnp.maximum, [jnp.max(jnp.where(rr, vr, -jnp.inf))
                                          for rr, vr in zip(real, v)])

  def masked_min(v):
    return functools.reduce(jnp.minimum, [jnp.min(jnp.where(rr, vr, jnp.inf))
                                          for rr, vr in zip(real, v)])

  def step_length(v, dv):
    return functools.reduce(jnp.minimum, [_step_length(a, b) for a, b in zip(v, dv)])

  # Initialization (CVXOPT/qpax): x, y minimize ½xᵀQx + qᵀx + ½‖Gx − h‖² s.t. Ax = b; then s and z
  # are G x − h shifted into the positive orthant.
  Hinv, AHinv, Finv = schur(hessian(None))
  r = _tmap(lambda a, qc: a - qc, _bmtv(G, h), q)
  y = _mv(Finv, ah_mv(AHinv, r) - b)
  x = _qmv(Hinv, _tmap(lambda a, c: a - c, r, a_mtv(y)))
  e = _tmap(lambda a, hr: a - hr, _bmv(G, x), h)
  e_max, e_min = masked_max(e), masked_min(e)
  s = _tmap(lambda rr, er: jnp.where(rr, jnp.where(e_max < 0, -er, -er + (1.0 + e_max)), 1.0),
            real, e)
  z = _tmap(lambda rr, er: jnp.where(rr, jnp.where(e_min <= 0, er + (1.0 - e_min), er), 0.0),
            real, e)

  def step(_, state):
    x, s, z, y = state
    s = _tmap(lambda rr, a: jnp.where(rr, floor_s(a), 1.0), real, s)
    z = _tmap(lambda rr, a: jnp.where(rr, clamp_z(a), 0.0), real, z)
    r1 = _tmap(lambda a, qc, c, d: a + qc + c + d, _qmv(Q, x), q, a_mtv(y), _bmtv(G, z))
    r2 = _tmap(jnp.multiply, s, z)
    r3 = _tmap(lambda a, sr, hr: a + sr - hr, _bmv(G, x), s, h)
    r4 = a_mv(x) - b
    Hinv, AHinv, Finv = schur(hessian(_tmap(jnp.divide, z, s)))

    def newton(v1, v2, v3, v4):
      t = _tmap(lambda zr, a, c, sr: (zr * a - c) / sr, z, v3, v2, s)
      p1 = _tmap(jnp.add, v1, _bmtv(G, t))
      if AtA is not None:  # the ρ AᵀA dx added to H, on A dx = v4
        p1 = _tmap(jnp.add, p1, a_mtv(v4))
      dy = _mv(Finv, ah_mv(AHinv, p1) - v4)
      dx = _qmv(Hinv, _tmap(jnp.subtract, p1, a_mtv(dy)))
      ds = _tmap(jnp.subtract, v3, _bmv(G, dx))
      dz = _tmap(lambda a, zr, d, sr: (a - zr * d) / sr, v2, z, ds, s)
      return dx, ds, dz, dy

    neg = lambda t: _tmap(jnp.negative, t)
    # Predictor (affine scaling) direction.
    _, ds_a, dz_a, _ = newton(neg(r1), neg(r2), neg(r3), -r4)
    alpha_a = jnp.minimum(step_length(s, ds_a), step_length(z, dz_a))
    gap = _sum(jnp.sum(a) for a in r2)
    mu = gap / p
    sigma = (_sum(jnp.sum((sr + alpha_a * a) * (zr + alpha_a * c))
                  for sr, a, zr, c in zip(s, ds_a, z, dz_a)) / gap) ** 3
    # Corrector with centering; padded rows keep a zero right-hand side.
    v2 = _tmap(lambda rr, a, c, d: jnp.where(rr, sigma * mu - a * c - d, 0.0), real, ds_a, dz_a, r2)
    dx, ds, dz, dy = newton(neg(r1), v2, neg(r3), -r4)
    alpha = 0.99 * jnp.minimum(step_length(s, ds), step_length(z, dz))
    if stabilize:
      # μ of the new iterate as the next step sees it (floored), against this step's; a step
      # that raises it too far is shortened to `HOLD_STEP` of its length.
      mu_new = _sum(jnp.sum(jnp.where(rr, floor_s(a + alpha * da) * clamp_z(c + alpha * dc),
                                      0.0))
                    for rr, a, da, c, dc in zip(real, s, ds, z, dz)) / p
      hold = (mu < MU_HOLD) & (mu_new > MU_GROWTH * mu)
      alpha = jnp.where(hold, HOLD_STEP * alpha, alpha)
    upd = lambda v, dv: _tmap(lambda a, c: a + alpha * c, v, dv)
    new = upd(x, dx), upd(s, ds), upd(z, dz), y + alpha * dy
    if stabilize:
      # A step that leaves x or y non-finite is not taken: the iterate keeps its last finite
      # value, for the caller's acceptance test to judge (module docstring, "Finite"). Non-finite
      # s and z are not checked: the next step's floor and cap reset them.
      # (a float max over the tiles: Pallas' Triton lowering has no `reduce_and`)
      bad = functools.reduce(jnp.maximum, [jnp.max(jnp.where(jnp.isfinite(a), 0.0, 1.0))
                                           for a in jax.tree.leaves((new[0], new[3]))])
      finite = bad == 0.0
      new = jax.tree.map(lambda a, c: jnp.where(finite, a, c), new, (x, s, z, y))
    return new

  x, s, z, y = lax.fori_loop(0, iterations, step, (x, s, z, y))
  # Multipliers of the given QP.
  return Result(x, s, _tmap(lambda a: a / scale, z), y / scale)


def _equilibrate(Q, q, A, At, n_real, dot):
  """The equilibrated QP's tiles (module docstring): (c Q, c q, c, ρ c AᵀA).

  Q: upper tiles (padding: 1 on the diagonal, kept); q: tiles; A, At: column tiles of A and Aᵀ;
  n_real: real variables per tile. ρ c AᵀA (upper tiles) is what the Newton matrix adds.
  """
  nc = len(q)
  eye = [_iota(Q[c][c].shape, 0) == _iota(Q[c][c].shape, 1) for c in range(nc)]
  real = [_iota((q[c].shape[0],), 0) < n_real[c] for c in range(nc)]

  def max_diag(T):  # largest real diagonal entry of upper tiles T
    return functools.reduce(jnp.maximum, [
        jnp.max(jnp.where(real[c], jnp.sum(jnp.where(eye[c], T[c][c], 0.0), axis=1), 0.0))
        for c in range(nc)])

  tiny = jnp.finfo(q[0].dtype).tiny
  scale = 1.0 / jnp.maximum(max_diag(Q), tiny)
  AtA = [[dot(At[c], A[d]) if c <= d else None for d in range(nc)] for c in range(nc)]
  rho = AUGMENTATION / jnp.maximum(max_diag(AtA), tiny)  # in the units of c Q
  pad = [eye[c] & ~real[c][:, None] for c in range(nc)]  # padded diagonal: stays 1
  Qs = tuple(tuple((jnp.where(pad[c], 1.0, scale * Q[c][d]) if c == d else scale * Q[c][d])
                   if c <= d else None for d in range(nc)) for c in range(nc))
  qs = tuple(scale * qc for qc in q)
  AtA = tuple(tuple(rho * AtA[c][d] if c <= d else None for d in range(nc)) for c in range(nc))
  return Qs, qs, scale, AtA


def pad_qp(Q, q, A, b, G, h, sizes):
  """Zero-pads one QP (leading batch axes allowed) to `sizes` = (N, M, P).

  Q is symmetrized (½(Q + Qᵀ), as qpax does) and gets 1 on its padded diagonal; padded rows of h
  are 1 (the inactive 0·x ≤ 1).

  Returns:
    (Q, q, A, b, G, h) padded.
  """
  n, m, p = Q.shape[-1], A.shape[-2], G.shape[-2]
  N, M, P = sizes
  if N < n or M < m or P < p:
    raise ValueError(f"padded sizes {(N, M, P)} smaller than the QP's {(n, m, p)}")
  lead = Q.shape[:-2]

  def pad(a, *widths, value=0.0):
    return jnp.pad(a, [(0, 0)] * len(lead) + [(0, w) for w in widths], constant_values=value)

  Q = 0.5 * (Q + jnp.swapaxes(Q, -1, -2))
  Qp = pad(Q, N - n, N - n) + jnp.diag((jnp.arange(N) >= n).astype(Q.dtype))
  return (Qp, pad(q, N - n), pad(A, M - m, N - n), pad(b, M - m), pad(G, P - p, N - n),
          pad(h, P - p, value=1.0))


TILINGS = ("split", "pow2")
TILING = "split"  # default: tiles (32, 16) for 42 variables, (64, 16) for 72 inequalities


def tile_sizes(k: int, tiling: str = TILING, max_tiles: int = 3) -> tuple[int, ...]:
  """Power-of-two tiles (≥ 16, non-increasing) that cover k.

  "pow2": one tile, the next power of two. "split": the fewest padded entries, then the fewest
  tiles, with at most `max_tiles` tiles, each holding at least one real entry (42 -> (32, 16),
  72 -> (64, 16), 44 -> (32, 16), 28 -> (32,), 6 -> (16,)).
  """
  if tiling == "pow2":
    return (_next_pow2(k),)
  if tiling != "split":
    raise ValueError(f"unknown tiling {tiling!r}; expected one of {TILINGS}")
  powers = [16 << i for i in range(12) if (16 << i) < 2 * max(k, 16)]
  best = None
  for count in range(1, max_tiles + 1):
    for tiles in itertools.combinations_with_replacement(sorted(powers, reverse=True), count):
      if sum(tiles) >= k and sum(tiles[:-1]) < k:
        key = (sum(tiles), count)
        if best is None or key < best[0]:
          best = (key, tiles)
  return best[1]


def _reals(tiles, k):
  """Real entries per tile when k entries fill the tiles in order."""
  offsets = np.cumsum((0,) + tuple(tiles))[:-1]
  return tuple(int(min(t, max(0, k - o))) for t, o in zip(tiles, offsets))


class Layout(NamedTuple):
  """Static tiling of one QP: column tiles of the variables, row tiles of the inequalities."""

  n_tiles: tuple
  p_tiles: tuple
  M: int
  n: int
  m: int
  p: int

  @property
  def n_real(self):
    return _reals(self.n_tiles, self.n)

  @property
  def p_real(self):
    return _reals(self.p_tiles, self.p)


def layout_for(n: int, m: int, p: int, tiling: str = TILING, sizes=None) -> Layout:
  """The `Layout` of an (n, m, p) QP: `sizes` = (N, M, P) forces one tile each."""
  if sizes is not None:
    N, M, P = sizes
    if N < n or M < m or P < p:
      raise ValueError(f"padded sizes {(N, M, P)} smaller than the QP's {(n, m, p)}")
    return Layout((N,), (P,), M, n, m, p)
  return Layout(tile_sizes(n, tiling), tile_sizes(p, tiling), _next_pow2(m, M_PAD), n, m, p)


def tile_qp(Q, q, A, b, G, h, layout: Layout):
  """Pads one QP (leading batch axes allowed) and cuts it into the tiles of `layout`.

  Returns:
    (Q, q, A, b, G, h) as `solve_tiled` takes them (Q: upper tiles only).
  """
  Qp, qp, Ap, bp, Gp, hp = pad_qp(Q, q, A, b, G, h, (sum(layout.n_tiles), layout.M,
                                                     sum(layout.p_tiles)))
  no = np.cumsum((0,) + layout.n_tiles)
  po = np.cumsum((0,) + layout.p_tiles)
  nc, nr = len(layout.n_tiles), len(layout.p_tiles)
  cols = lambda c: slice(int(no[c]), int(no[c + 1]))
  rows = lambda r: slice(int(po[r]), int(po[r + 1]))
  Qt = tuple(tuple(Qp[..., cols(c), cols(d)] if c <= d else None for d in range(nc))
             for c in range(nc))
  qt = tuple(qp[..., cols(c)] for c in range(nc))
  At = tuple(Ap[..., :, cols(c)] for c in range(nc))
  Gt = tuple(tuple(Gp[..., rows(r), cols(c)] for c in range(nc)) for r in range(nr))
  ht = tuple(hp[..., rows(r)] for r in range(nr))
  return Qt, qt, At, bp, Gt, ht


def _untile(res: Result, layout: Layout) -> Result:
  """Concatenates the tiles and drops the padding."""
  cat = lambda t: t[0] if len(t) == 1 else jnp.concatenate(t, axis=-1)
  return Result(cat(res.x)[..., :layout.n], cat(res.s)[..., :layout.p],
                cat(res.z)[..., :layout.p], res.y[..., :layout.m])


def _solver(layout: Layout, iterations: int, dot, stabilize: bool = True):
  return functools.partial(solve_tiled, n_real=layout.n_real, p_real=layout.p_real, m=layout.m,
                           iterations=iterations, dot=dot, stabilize=stabilize)


def solve(Q, q, A, b, G, h, iterations: int, *, tiling: str = TILING, sizes=None,
          stabilize: bool = True) -> Result:
  """One unpadded QP in XLA (tiles, runs `solve_tiled`, untiles). `vmap` it.

  Options as in `solve_batched`.
  """
  layout = layout_for(Q.shape[-1], A.shape[-2], G.shape[-2], tiling, sizes)
  fn = _solver(layout, iterations, xla_dot, stabilize)
  return _untile(fn(*tile_qp(Q, q, A, b, G, h, layout)), layout)


def _kernel(*refs, treedef, n_in, solver):
  data = jax.tree.unflatten(treedef, [r[...] for r in refs[:n_in]])
  res = solver(*data)
  for ref, value in zip(refs[n_in:], jax.tree.leaves(res)):
    ref[...] = value


def _compiler_params(num_warps):
  if num_warps is None:
    return None
  from jax.experimental.pallas import triton as plt
  return plt.CompilerParams(num_warps=num_warps, num_stages=1)


def _pallas_call(tiles, layout, iterations, *, batched, interpret, num_warps, stabilize=True):
  """One `pallas_call` on the tiled QP(s): grid (B,) if batched, else a single program."""
  from jax.experimental import pallas as pl
  interpret = jax.default_backend() != "gpu" if interpret is None else interpret
  solver = _solver(layout, iterations, xla_dot if interpret else pallas_dot, stabilize)
  leaves, treedef = jax.tree.flatten(tiles)
  nc, nr = len(layout.n_tiles), len(layout.p_tiles)
  out_sizes = list(layout.n_tiles) + list(layout.p_tiles) * 2 + [layout.M]
  dtype = leaves[0].dtype
  kernel = functools.partial(_kernel, treedef=treedef, n_in=len(leaves), solver=solver)
  params = dict(interpret=interpret, compiler_params=_compiler_params(num_warps))
  if batched:
    B = leaves[0].shape[0]

    def spec(shape):  # one QP's block: squeeze the batch axis
      zeros = (0,) * (len(shape) - 1)
      return pl.BlockSpec((None,) + tuple(shape[1:]), lambda i: (i,) + zeros)

    out_shape = [jax.ShapeDtypeStruct((B, k), dtype) for k in out_sizes]
    call = pl.pallas_call(kernel, out_shape=out_shape, grid=(B,),
                          in_specs=[spec(a.shape) for a in leaves],
                          out_specs=[spec(o.shape) for o in out_shape],
                          name="dense_ip_batched", **params)
  else:
    out_shape = [jax.ShapeDtypeStruct((k,), dtype) for k in out_sizes]
    call = pl.pallas_call(kernel, out_shape=out_shape, name="dense_ip", **params)
  out = call(*leaves)
  return Result(tuple(out[:nc]), tuple(out[nc:nc + nr]), tuple(out[nc + nr:nc + 2 * nr]), out[-1])


def solve_pallas(Q, q, A, b, G, h, iterations: int, *, tiling: str = TILING, sizes=None,
                 interpret=None, num_warps: int | None = NUM_WARPS,
                 stabilize: bool = True) -> Result:
  """One unpadded QP through a grid-less `pallas_call` (one program).

  Meant to be `vmap`ped: Pallas' batching rule turns the batch axis into the kernel's grid, one
  program per QP, so a controller written for one QP gets the fused batched solve. Called alone it
  launches a single program (no use on a GPU). Options as in `solve_batched`.
  """
  layout = layout_for(Q.shape[-1], A.shape[-2], G.shape[-2], tiling, sizes)
  res = _pallas_call(tile_qp(Q, q, A, b, G, h, layout), layout, iterations, batched=False,
                     interpret=interpret, num_warps=num_warps, stabilize=stabilize)
  return _untile(res, layout)


def solve_batched(Q, q, A, b, G, h, iterations: int, backend: str = "jax", interpret=None, *,
                  tiling: str = TILING, sizes=None, num_warps: int | None = NUM_WARPS,
                  stabilize: bool = True) -> Result:
  """A batch of QPs: Q (B, n, n), q (B, n), A (B, m, n), b (B, m), G (B, p, n), h (B, p).

  The "pallas" backend is meant for float32 on a GPU (Triton); "jax" takes any float dtype.

  Args:
    iterations: fixed number of interior point steps (Python int).
    backend: "jax" (`vmap` of `solve_tiled` in XLA; CPU and the GPU reference) or "pallas" (one
      `pallas_call` with grid (B,), one QP per program, all iterations fused in one launch).
    interpret: run the Pallas kernel in interpret mode (None: off-GPU only). Ignored for "jax".
    tiling: "split" (power-of-two tiles with the least padding, e.g. 32 + 16 for 42 variables) or
      "pow2" (one tile each: n, p padded to the next power of two).
    sizes: (N, M, P) forces one tile each of these sizes (overrides `tiling`).
    num_warps: Triton warps per program (None: Triton's default, 4).
    stabilize: the stabilized iteration (module docstring; the default), or qpax's iteration on
      the QP as given (False).

  Returns:
    `Result` with unpadded (B, ·) arrays.
  """
  layout = layout_for(Q.shape[-1], A.shape[-2], G.shape[-2], tiling, sizes)
  tiles = tile_qp(Q, q, A, b, G, h, layout)
  if backend == "jax":
    res = jax.vmap(_solver(layout, iterations, xla_dot, stabilize))(*tiles)
  elif backend == "pallas":
    res = _pallas_call(tiles, layout, iterations, batched=True, interpret=interpret,
                       num_warps=num_warps, stabilize=stabilize)
  else:
    raise ValueError(f"unknown backend {backend!r}; expected 'jax' or 'pallas'")
  return _untile(res, layout)
