"""The batched controller of benchmarks/wbc.py (`wbc_jax.batch.batched_control`): on a CPU, qpax
solves go through `lax.map` chunks."""

import dataclasses
import re

import jax
import numpy as np
import pytest

from wbc_jax import batch
from wbc_jax import controller

pytestmark = pytest.mark.slow  # one test, ~30 s of compiles

CPU_QPAX_MAX_BATCH = batch.CPU_QPAX_MAX_BATCH


def _perturbed_states(standing, name, n):
  """n perturbed standing states of `name` with a CoM push, stacked (numpy, leading axis n)."""
  cases = []
  for seed in range(n):
    _, dyn, ref = standing(name, perturb=0.02, seed=seed)
    cases.append((dyn, ref._replace(dcm=ref.dcm + np.array([0.02, -0.01, 0.0]))))
  stack = lambda xs: jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *xs)
  return stack([c[0] for c in cases]), stack([c[1] for c in cases])


def test_cpu_qpax_chunks_agree_with_dense(standing, cast):
  # 11 states: one full chunk of 8 and a remainder of 3.
  r, _, _ = standing("bruce")
  cfg = controller.WBCConfig.for_robot(r)
  dyn, ref = _perturbed_states(standing, "bruce", CPU_QPAX_MAX_BATCH + 3)
  out = {}
  for solver in ("qpax", "dense"):
    c = dataclasses.replace(cfg, qp_solver=solver)
    f = batch.batched_control(c)
    hlo = f.lower(cast(dyn, np.float32), cast(ref, np.float32)).as_text()
    lapack = [l for l in hlo.splitlines() if "lapack_" in l]
    if solver == "qpax":
      # qpax factorizes with LAPACK; every batched call is a chunk of at most 8, never all 11.
      batches = {int(b) for l in lapack for b in re.findall(r"tensor<(\d+)x\d+x\d+x", l)}
      assert lapack and batches and max(batches) <= CPU_QPAX_MAX_BATCH, batches
    else:
      assert not lapack
    tau, diag = f(cast(dyn, np.float32), cast(ref, np.float32))
    tau = np.asarray(tau)
    assert tau.shape == (CPU_QPAX_MAX_BATCH + 3, len(cfg.torque_limits))
    assert np.isfinite(tau).all() and not np.asarray(diag.fallback).any()
    out[solver] = tau
  rel = np.abs(out["qpax"] - out["dense"]).max() / np.abs(out["dense"]).max()
  assert rel < 1e-3, rel
