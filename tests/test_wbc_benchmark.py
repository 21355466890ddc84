"""benchmarks/wbc.py's batched controller: on a CPU, qpax solves go through `lax.map` chunks."""

import dataclasses
import os
import re
import sys

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import wbc as bench  # noqa: E402  pylint: disable=g-import-not-at-top

CPU_QPAX_MAX_BATCH = bench.CPU_QPAX_MAX_BATCH


def test_cpu_qpax_chunks_agree_with_dense():
  # 11 states: one full chunk of 8 and a remainder of 3.
  _, cfg, dyn, ref = bench.sample_states("bruce", CPU_QPAX_MAX_BATCH + 3, seconds=1.0)
  out = {}
  for solver in ("qpax", "dense"):
    c = dataclasses.replace(cfg, qp_solver=solver)
    f = bench._map_control(c)  # pylint: disable=protected-access
    hlo = f.lower(bench._cast(dyn, np.float32), bench._cast(ref, np.float32)).as_text()
    lapack = [l for l in hlo.splitlines() if "lapack_" in l]
    if solver == "qpax":
      # qpax factorizes with LAPACK; every batched call is a chunk of at most 8, never all 11.
      batches = {int(b) for l in lapack for b in re.findall(r"tensor<(\d+)x\d+x\d+x", l)}
      assert lapack and batches and max(batches) <= CPU_QPAX_MAX_BATCH, batches
    else:
      assert not lapack
    tau, diag = f(bench._cast(dyn, np.float32), bench._cast(ref, np.float32))
    tau = np.asarray(tau)
    assert tau.shape == (CPU_QPAX_MAX_BATCH + 3, len(cfg.torque_limits))
    assert np.isfinite(tau).all() and not np.asarray(diag.fallback).any()
    out[solver] = tau
  rel = np.abs(out["qpax"] - out["dense"]).max() / np.abs(out["dense"]).max()
  assert rel < 1e-3, rel
