"""The whole-body controller over a leading batch axis, safe on a CPU.

`batched_control(cfg)` is `jit(vmap(control))`, except where the QPs go to qpax on a CPU: qpax's
batched LAPACK kernels can deadlock jaxlib's CPU thread pool when large batches run at once
(`wbc_jax.qp.resolve_solver`), so there the states go through `lax.map` in chunks of at most
`CPU_QPAX_MAX_BATCH`.
"""

from __future__ import annotations

from typing import Callable

import jax

from wbc_jax import controller
from wbc_jax import qp as qplib

# Largest batch of qpax solves handed to jaxlib's CPU LAPACK kernels at once.
CPU_QPAX_MAX_BATCH = 8


def batched_control(cfg: controller.WBCConfig,
                    cpu_qpax_max_batch: int = CPU_QPAX_MAX_BATCH) -> Callable:
  """Jitted `(dyn, ref) -> (tau, diagnostics)` of `controller.control` with config `cfg` over the
  leading axis of `dyn` and `ref` (B states, any B).

  On a CPU with `cfg.qp_solver` resolving to "qpax", the B solves run through `lax.map` in chunks
  of `cpu_qpax_max_batch` (and one smaller chunk of the remainder); otherwise it is one `vmap`.
  """
  one = lambda d, r: controller.control(d, r, cfg)
  if jax.default_backend() == "cpu" and qplib.resolve_solver(cfg.qp_solver) == "qpax":
    return jax.jit(lambda d, r: jax.lax.map(lambda a: one(*a), (d, r),
                                            batch_size=cpu_qpax_max_batch))
  return jax.jit(jax.vmap(one))
