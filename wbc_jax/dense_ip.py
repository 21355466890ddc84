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

The step is 0.99 × the largest α ≤ 1 that keeps s, z > 0; s and z are floored at √ε at the start of
every step (as qpax does), so that the float32 weights z/s stay bounded.

Why this form: qpax on a GPU spends each iteration in dozens of small batched cuSolver/cuBLAS
Cholesky and triangular-solve launches. Here every operation is one a Pallas Triton kernel can
express, so a whole solve — all iterations — is ONE kernel launch with one QP per program, the data
staying in registers/shared memory:

* H and F are inverted explicitly with the in-place Gauss-Jordan sweep operator (`sweep_inverse`),
  a `fori_loop` over the pivots whose row/column are read with masked reductions — no
  factorization routine, no dynamic indexing, no gather/scatter;
* every linear solve is then a matrix-vector product written as broadcast-multiply-sum;
* the three matrix-matrix products per step (Gᵀ diag(w) G, A H⁻¹, (A H⁻¹) Aᵀ) go through an
  injectable `dot` (`jnp.dot` at HIGHEST precision in the XLA path, Pallas' Triton `dot` with TF32
  off in the kernel).

Arrays are zero-padded to power-of-two sizes N ≥ n, P ≥ p and M ≥ m (Triton's block shapes; every
`dot` operand dimension ≥ 16). The padding is exact: padded variables have Q = 1 on the diagonal and
zero q, A and G columns, so they stay at 0; padded inequality rows (0·x ≤ 1) are masked to s = 1,
z = 0 with zero steps and do not enter μ, σ or the step length; padded equality rows (0 = 0) get 1
on the diagonal of F, so their multiplier is exactly 0.

Entry points: `solve_padded` (one padded QP; the function the kernel runs), `solve` (one unpadded
QP, XLA; `vmap` it), `solve_pallas` (one unpadded QP through a grid-less `pallas_call`; `vmap`
adds the grid) and `solve_batched` (a batch, backend "jax" or "pallas").
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

M_PAD = 16  # padded number of equality rows (Triton's minimum dot dimension)
NUM_WARPS = 4  # Triton warps per program (one QP); see benchmarks/dense_ip_sass.py


class Result(NamedTuple):
  """Primal-dual iterate after the last step (unpadded unless returned by `solve_padded`)."""

  x: jax.Array  # (..., n)
  s: jax.Array  # (..., p) slacks of G x ≤ h
  z: jax.Array  # (..., p) inequality multipliers
  y: jax.Array  # (..., m) equality multipliers


def _next_pow2(k: int, minimum: int = 16) -> int:
  size = minimum
  while size < k:
    size *= 2
  return size


def padded_sizes(n: int, m: int, p: int) -> tuple[int, int, int]:
  """(N, M, P): power-of-two sizes ≥ 16 for n variables, m equalities and p inequalities."""
  return _next_pow2(n), _next_pow2(m, M_PAD), _next_pow2(p)


def xla_dot(a: jax.Array, b: jax.Array) -> jax.Array:
  """Matrix product in full float32 (no TF32/bf16 passes): the XLA path's `dot`."""
  return jnp.dot(a, b, precision=lax.Precision.HIGHEST)


def pallas_dot(a: jax.Array, b: jax.Array) -> jax.Array:
  """Matrix product inside a Pallas Triton kernel, IEEE float32 (TF32 off)."""
  from jax.experimental.pallas import triton as plt
  return plt.dot(a, b, allow_tf32=False)


def pallas_dot_tf32x3(a: jax.Array, b: jax.Array) -> jax.Array:
  """Matrix product inside a Pallas Triton kernel as 3 TF32 tensor-core products (≈ float32)."""
  from jax.experimental.pallas import triton as plt
  return plt.dot(a, b, precision=lax.DotAlgorithmPreset.TF32_TF32_F32_X3)


def _to_tf32(a: jax.Array) -> jax.Array:
  """Truncates float32 to TF32's 10 mantissa bits (bit mask; for the emulation)."""
  bits = lax.bitcast_convert_type(a, jnp.int32)
  return lax.bitcast_convert_type(bits & jnp.int32(-8192), jnp.float32)


def tf32x3_dot_emulated(a: jax.Array, b: jax.Array) -> jax.Array:
  """3xTF32 in float32 arithmetic: a_hi b_hi + a_hi b_lo + a_lo b_hi with TF32 parts.

  What `pallas_dot_tf32x3` does on tensor cores (there with round-to-nearest splits), for XLA on
  CPU and Pallas' interpret mode, where the TF32 algorithms do not exist.
  """
  a_hi, b_hi = _to_tf32(a), _to_tf32(b)
  a_lo, b_lo = _to_tf32(a - a_hi), _to_tf32(b - b_hi)
  return xla_dot(a_hi, b_lo) + xla_dot(a_lo, b_hi) + xla_dot(a_hi, b_hi)


DOT_PRECISIONS = ("ieee", "tf32x3")


def _dot_for(precision: str, pallas: bool, interpret: bool):
  """The `dot` for a precision ("ieee" or "tf32x3") and a backend."""
  if precision == "ieee":
    return pallas_dot if pallas and not interpret else xla_dot
  if precision == "tf32x3":
    if pallas and not interpret:
      return pallas_dot_tf32x3
    if jax.default_backend() == "gpu":
      return lambda a, b: jnp.dot(a, b, precision=lax.DotAlgorithmPreset.TF32_TF32_F32_X3,
                                  preferred_element_type=jnp.float32)
    return tf32x3_dot_emulated
  raise ValueError(f"unknown dot precision {precision!r}; expected one of {DOT_PRECISIONS}")


def _mv(A: jax.Array, x: jax.Array) -> jax.Array:
  """A x as broadcast-multiply-sum. A: (r, c), x: (c,) -> (r,)."""
  return jnp.sum(A * x[None, :], axis=1)


def _mtv(A: jax.Array, x: jax.Array) -> jax.Array:
  """Aᵀ x as broadcast-multiply-sum. A: (r, c), x: (r,) -> (c,)."""
  return jnp.sum(A * x[:, None], axis=0)


def _iota(shape, dim):
  return lax.broadcasted_iota(jnp.int32, shape, dim)


def sweep_inverse(S: jax.Array, n: int) -> jax.Array:
  """Inverse of a symmetric positive definite matrix by the in-place Gauss-Jordan sweep operator.

  Sweeping pivot k maps S to S̃ with

      S̃_kk = −1/d,   S̃_ik = S̃_ki = S_ik / d,   S̃_ij = S_ij − S_ik S_kj / d   (d = S_kk),

  and sweeping every pivot leaves −S⁻¹. The loop is a `fori_loop` over the pivots with a static trip
  count; column k is read with a masked reduction over an iota (S stays symmetric up to rounding,
  so row k is taken equal to it), the update is a rank-1 FMA, and `where` sets row/column k, so the
  routine lowers to Triton (no dynamic indexing). No pivoting: the pivots of an SPD matrix are its
  Schur complements, > 0.

  Args:
    S: (K, K) symmetric; rows and columns ≥ n must be zero except for 1 on the diagonal (padding).
    n: number of leading pivots to sweep (the real size; a Python int).

  Returns:
    (K, K) S⁻¹, with the identity kept on the padded block.
  """
  K = S.shape[0]
  rows, cols = _iota((K, K), 0), _iota((K, K), 1)
  idx = _iota((K,), 0)
  # The padded identity block is never swept; flipping its sign here makes the final negation
  # return it as +1 (the inverse of the padding).
  S = jnp.where((rows == cols) & (rows >= n), -S, S)

  def pivot(k, S):
    ek = idx == k
    col = jnp.sum(jnp.where(ek[None, :], S, 0.0), axis=1)  # S[:, k]
    dinv = 1.0 / jnp.sum(jnp.where(ek, col, 0.0))  # 1 / S[k, k]
    u = col * dinv
    v = jnp.where(ek, -dinv, u)  # new row/column k
    S = S - u[:, None] * col[None, :]  # one FMA per entry
    S = jnp.where(ek[:, None], v[None, :], S)
    return jnp.where(ek[None, :], v[:, None], S)

  return -lax.fori_loop(0, n, pivot, S)


def _step_length(v: jax.Array, dv: jax.Array) -> jax.Array:
  """Largest α ≤ 1 with v + α dv ≥ 0 (v > 0)."""
  neg = dv < 0
  ratio = -v / jnp.where(neg, dv, -1.0)
  return jnp.minimum(1.0, jnp.min(jnp.where(neg, ratio, 1.0)))


def solve_padded(Q: jax.Array, q: jax.Array, A: jax.Array, b: jax.Array, G: jax.Array,
                 h: jax.Array, *, n: int, m: int, p: int, iterations: int,
                 dot: Callable[[jax.Array, jax.Array], jax.Array] = xla_dot,
                 refine: int = 0) -> Result:
  """One padded QP, `iterations` Mehrotra predictor-corrector steps (see the module docstring).

  Written only with operations that Pallas' Triton backend lowers (elementwise ops, `where`,
  reductions, iota, `fori_loop` with a static trip count, and `dot`), so the same function runs
  under `jax.vmap` in XLA and inside one `pallas_call` program.

  Args:
    Q: (N, N) symmetric positive definite; padded block = identity, zero elsewhere.
    q: (N,), zero on padded entries.
    A: (M, N) with zero padded rows and columns; b: (M,) with zero padded entries.
    G: (P, N) with zero padded rows and columns; h: (P,) with 1 on padded rows.
    n, m, p: the real sizes (Python ints).
    iterations: fixed number of interior point steps (Python int; no early exit).
    dot: matrix product used for the three matrix-matrix products per step.
    refine: steps of iterative refinement of each Newton solve against the unreduced system.

  Returns:
    `Result` with padded x (N,), s (P,), z (P,), y (M,). Non-finite inputs give non-finite x.
  """
  P, M = G.shape[0], A.shape[0]
  dtype = Q.dtype
  floor = float(jnp.finfo(dtype).eps) ** 0.5
  real = _iota((P,), 0) < p  # inequality rows that are not padding
  eq_pad = (_iota((M, M), 0) == _iota((M, M), 1)) & (_iota((M, M), 0) >= m)
  At = A.T

  def schur(H):
    """H⁻¹, A H⁻¹ and F⁻¹ = (A H⁻¹ Aᵀ + I_pad)⁻¹."""
    Hinv = sweep_inverse(H, n)
    AHinv = dot(A, Hinv)
    F = dot(AHinv, At)
    F = jnp.where(eq_pad, 1.0, F)
    return Hinv, AHinv, sweep_inverse(F, m)

  # Initialization (CVXOPT/qpax): x, y minimize ½xᵀQx + qᵀx + ½‖Gx − h‖² s.t. Ax = b; then s and z
  # are G x − h shifted into the positive orthant.
  Hinv, AHinv, Finv = schur(Q + dot(G.T, G))
  r = _mtv(G, h) - q
  y = _mv(Finv, _mv(AHinv, r) - b)
  x = _mv(Hinv, r - _mtv(A, y))
  e = _mv(G, x) - h
  e_max = jnp.max(jnp.where(real, e, -jnp.inf))
  e_min = jnp.min(jnp.where(real, e, jnp.inf))
  s = jnp.where(e_max < 0, -e, -e + (1.0 + e_max))
  z = jnp.where(e_min <= 0, e + (1.0 - e_min), e)
  s = jnp.where(real, s, 1.0)
  z = jnp.where(real, z, 0.0)

  def step(_, state):
    x, s, z, y = state
    s = jnp.where(real, jnp.maximum(s, floor), 1.0)
    z = jnp.where(real, jnp.maximum(z, floor), 0.0)
    r1 = _mv(Q, x) + q + _mtv(A, y) + _mtv(G, z)
    r2 = s * z
    r3 = _mv(G, x) + s - h
    r4 = _mv(A, x) - b
    w = z / s
    H = Q + dot(G.T * w[None, :], G)
    Hinv, AHinv, Finv = schur(H)

    def newton_once(v1, v2, v3, v4):
      p1 = v1 + _mtv(G, (z * v3 - v2) / s)
      dy = _mv(Finv, _mv(AHinv, p1) - v4)
      dx = _mv(Hinv, p1 - _mtv(A, dy))
      ds = v3 - _mv(G, dx)
      dz = (v2 - z * ds) / s
      return dx, ds, dz, dy

    def newton(v1, v2, v3, v4):
      dx, ds, dz, dy = newton_once(v1, v2, v3, v4)
      for _ in range(refine):
        e1 = v1 - (_mv(Q, dx) + _mtv(A, dy) + _mtv(G, dz))
        e2 = jnp.where(real, v2 - (z * ds + s * dz), 0.0)
        e3 = v3 - (_mv(G, dx) + ds)
        e4 = v4 - _mv(A, dx)
        cx, cs, cz, cy = newton_once(e1, e2, e3, e4)
        dx, ds, dz, dy = dx + cx, ds + cs, dz + cz, dy + cy
      return dx, ds, dz, dy

    # Predictor (affine scaling) direction.
    _, ds_a, dz_a, _ = newton(-r1, -r2, -r3, -r4)
    alpha_a = jnp.minimum(_step_length(s, ds_a), _step_length(z, dz_a))
    gap = jnp.sum(r2)
    mu = gap / p
    sigma = (jnp.sum((s + alpha_a * ds_a) * (z + alpha_a * dz_a)) / gap) ** 3
    # Corrector with centering; padded rows keep a zero right-hand side.
    v2 = jnp.where(real, sigma * mu - ds_a * dz_a - r2, 0.0)
    dx, ds, dz, dy = newton(-r1, v2, -r3, -r4)
    alpha = 0.99 * jnp.minimum(_step_length(s, ds), _step_length(z, dz))
    return x + alpha * dx, s + alpha * ds, z + alpha * dz, y + alpha * dy

  x, s, z, y = lax.fori_loop(0, iterations, step, (x, s, z, y))
  return Result(x, s, z, y)


def pad_qp(Q, q, A, b, G, h, sizes=None):
  """Zero-pads one QP (leading batch axes allowed) to `sizes` = (N, M, P) (default: `padded_sizes`).

  Q is symmetrized (½(Q + Qᵀ), as qpax does) and gets 1 on its padded diagonal; padded rows of h
  are 1 (the inactive 0·x ≤ 1).

  Returns:
    (Q, q, A, b, G, h) padded, and the real sizes (n, m, p).
  """
  n, m, p = Q.shape[-1], A.shape[-2], G.shape[-2]
  N, M, P = padded_sizes(n, m, p) if sizes is None else sizes
  if N < n or M < m or P < p:
    raise ValueError(f"padded sizes {(N, M, P)} smaller than the QP's {(n, m, p)}")
  lead = Q.shape[:-2]

  def pad(a, *widths, value=0.0):
    return jnp.pad(a, [(0, 0)] * len(lead) + [(0, w) for w in widths], constant_values=value)

  Q = 0.5 * (Q + jnp.swapaxes(Q, -1, -2))
  Qp = pad(Q, N - n, N - n) + jnp.diag((jnp.arange(N) >= n).astype(Q.dtype))
  padded = (Qp, pad(q, N - n), pad(A, M - m, N - n), pad(b, M - m), pad(G, P - p, N - n),
            pad(h, P - p, value=1.0))
  return padded, (n, m, p)


def _unpad(res: Result, n: int, m: int, p: int) -> Result:
  return Result(res.x[..., :n], res.s[..., :p], res.z[..., :p], res.y[..., :m])


def solve(Q, q, A, b, G, h, iterations: int, *, sizes=None, refine: int = 0,
          dot_precision: str = "ieee") -> Result:
  """One unpadded QP in XLA (pads, runs `solve_padded` with `xla_dot`, unpads). `vmap` it."""
  padded, (n, m, p) = pad_qp(Q, q, A, b, G, h, sizes)
  res = solve_padded(*padded, n=n, m=m, p=p, iterations=iterations, refine=refine,
                     dot=_dot_for(dot_precision, pallas=False, interpret=False))
  return _unpad(res, n, m, p)


def _kernel(Q_ref, q_ref, A_ref, b_ref, G_ref, h_ref, x_ref, s_ref, z_ref, y_ref, *, n, m, p,
            iterations, refine, dot):
  res = solve_padded(Q_ref[...], q_ref[...], A_ref[...], b_ref[...], G_ref[...], h_ref[...],
                     n=n, m=m, p=p, iterations=iterations, dot=dot, refine=refine)
  x_ref[...] = res.x
  s_ref[...] = res.s
  z_ref[...] = res.z
  y_ref[...] = res.y


def _compiler_params(num_warps):
  if num_warps is None:
    return None
  from jax.experimental.pallas import triton as plt
  return plt.CompilerParams(num_warps=num_warps, num_stages=1)


def _pallas_call(padded, real, iterations, *, batched, interpret, num_warps, refine,
                 dot_precision):
  from jax.experimental import pallas as pl
  n, m, p = real
  Qp, qp, Ap, bp, Gp, hp = padded
  N, M, P = Qp.shape[-1], Ap.shape[-2], Gp.shape[-2]
  kernel = functools.partial(_kernel, n=n, m=m, p=p, iterations=iterations, refine=refine,
                             dot=_dot_for(dot_precision, pallas=True, interpret=interpret))
  dtype = Qp.dtype
  if batched:
    B = Qp.shape[0]
    mat = lambda r, c: pl.BlockSpec((None, r, c), lambda i: (i, 0, 0))
    vec = lambda r: pl.BlockSpec((None, r), lambda i: (i, 0))
    out_shape = [jax.ShapeDtypeStruct((B, k), dtype) for k in (N, P, P, M)]
    call = pl.pallas_call(
        kernel, out_shape=out_shape, grid=(B,),
        in_specs=[mat(N, N), vec(N), mat(M, N), vec(M), mat(P, N), vec(P)],
        out_specs=[vec(N), vec(P), vec(P), vec(M)],
        interpret=interpret, compiler_params=_compiler_params(num_warps),
        name="dense_ip_batched")
  else:
    out_shape = [jax.ShapeDtypeStruct((k,), dtype) for k in (N, P, P, M)]
    call = pl.pallas_call(kernel, out_shape=out_shape, interpret=interpret,
                          compiler_params=_compiler_params(num_warps), name="dense_ip")
  return Result(*call(Qp, qp, Ap, bp, Gp, hp))


def _default_interpret(interpret):
  return jax.default_backend() != "gpu" if interpret is None else interpret


def solve_pallas(Q, q, A, b, G, h, iterations: int, *, sizes=None, interpret=None,
                 num_warps: int | None = NUM_WARPS, refine: int = 0,
                 dot_precision: str = "ieee") -> Result:
  """One unpadded QP through a grid-less `pallas_call` (one program).

  Meant to be `vmap`ped: Pallas' batching rule turns the batch axis into the kernel's grid, one
  program per QP, so a controller written for one QP gets the fused batched solve. Called alone it
  launches a single program (no use on a GPU). Options as in `solve_batched`.
  """
  padded, real = pad_qp(Q, q, A, b, G, h, sizes)
  res = _pallas_call(padded, real, iterations, batched=False,
                     interpret=_default_interpret(interpret), num_warps=num_warps, refine=refine,
                     dot_precision=dot_precision)
  return _unpad(res, *real)


def solve_batched(Q, q, A, b, G, h, iterations: int, backend: str = "jax", interpret=None, *,
                  sizes=None, num_warps: int | None = NUM_WARPS, refine: int = 0,
                  dot_precision: str = "ieee") -> Result:
  """A batch of QPs: Q (B, n, n), q (B, n), A (B, m, n), b (B, m), G (B, p, n), h (B, p).

  Args:
    iterations: fixed number of interior point steps (Python int).
    backend: "jax" (`vmap` of `solve_padded` in XLA; CPU and the GPU reference) or "pallas" (one
      `pallas_call` with grid (B,), one QP per program, all iterations fused in one launch).
    interpret: run the Pallas kernel in interpret mode (None: off-GPU only). Ignored for "jax".
    sizes: padded (N, M, P), default `padded_sizes(n, m, p)`.
    num_warps: Triton warps per program (None: Triton's default, 4).
    refine: iterative refinement steps per Newton solve (measured: no gain on the WBC's QPs).
    dot_precision: "ieee" (float32 FMA products, the default) or "tf32x3" (the three matrix
      products per step on tensor cores as 3 TF32 passes, ≈ float32 accuracy; emulated off-GPU).

  Returns:
    `Result` with unpadded (B, ·) arrays.
  """
  padded, real = pad_qp(Q, q, A, b, G, h, sizes)
  if backend == "jax":
    fn = functools.partial(solve_padded, n=real[0], m=real[1], p=real[2], iterations=iterations,
                           refine=refine, dot=_dot_for(dot_precision, pallas=False,
                                                       interpret=False))
    res = jax.vmap(fn)(*padded)
  elif backend == "pallas":
    res = _pallas_call(padded, real, iterations, batched=True,
                       interpret=_default_interpret(interpret), num_warps=num_warps, refine=refine,
                       dot_precision=dot_precision)
  else:
    raise ValueError(f"unknown backend {backend!r}; expected 'jax' or 'pallas'")
  return _unpad(res, *real)
