"""Static cost of the fused `wbc_jax.dense_ip` Pallas kernel, without a GPU.

    pip install triton          # any recent 3.x; only its compiler is used (no GPU, no torch)
    python benchmarks/dense_ip_sass.py --sizes 42,6,72 28,6,44 --warps 4,8 [--tiling split,pow2]

For each QP size (n, m, p) and Triton `num_warps` it
  1. lowers `dense_ip.solve_batched(backend="pallas")` for CUDA with jax's own Pallas-Triton
     lowering (this checks that every op of the per-QP function lowers to Triton IR),
  2. compiles that Triton IR to PTX with the pip `triton` package (target sm_90, the H100), and the
     PTX to SASS with `ptxas` (CUDA toolkit on PATH),
  3. prints registers and spills per thread, and the SASS loop bodies: the sweep loop (one pivot)
     and the interior point step, and a static estimate of warp-instructions per QP,

        (init + Σ_tiles n_c·sweep_H,c + m·sweep_F + iterations·(step + same sweeps)) · num_warps,

  to compare kernel variants. XLA compiles the kernel with its own Triton and ptxas, so registers
  and counts on the device can differ; the H100 issues about 132 SMs × 4 warp-instructions per
  cycle, so 1e6 QPs/s needs well under ~0.9e6 warp-instructions per QP.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
from jax import export

from wbc_jax import dense_ip

_COMPILE = r"""
import sys, triton
from triton.backends.compiler import GPUTarget
k = triton.compile(sys.argv[1], target=GPUTarget("cuda", 90, 32),
                   options={"num_warps": int(sys.argv[2]), "num_stages": 1})
open(sys.argv[3], "w").write(k.asm["ptx"])
"""


def triton_ir(n: int, m: int, p: int, iterations: int, tiling: str = dense_ip.TILING) -> str:
  """Triton IR (text) of the batched kernel for (n, m, p), from jax's Pallas lowering."""
  from jax._src.pallas.triton import pallas_call_registration as reg
  captured = {}
  lower = reg.lowering.lower_jaxpr_to_triton_module

  def capture(*args, **kwargs):
    res = lower(*args, **kwargs)
    captured["ir"] = res.module.operation.get_asm(enable_debug_info=False)
    return res

  reg.lowering.lower_jaxpr_to_triton_module = capture
  try:
    B = 8
    shapes = [(B, n, n), (B, n), (B, m, n), (B, m), (B, p, n), (B, p)]
    args = [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]
    fn = jax.jit(lambda *a: dense_ip.solve_batched(*a, iterations=iterations, backend="pallas",
                                                   interpret=False, tiling=tiling).x)
    export.export(fn, platforms=["cuda"], disabled_checks=[
        export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(*args)
  finally:
    reg.lowering.lower_jaxpr_to_triton_module = lower
  return captured["ir"]


def _ptxas() -> str:
  """The ptxas Triton itself picks for sm_90 (its PTX version follows that ptxas), else PATH's."""
  try:
    from triton.backends.nvidia import compiler
    return compiler.get_ptxas(90).path
  except (ImportError, AttributeError):
    return shutil.which("ptxas") or "ptxas"


def sass(ir: str, warps: int, workdir: str):
  """(ptxas info text, [(address, instruction)]) for the IR compiled at `warps`."""
  ttir = os.path.join(workdir, "kernel.ttir")
  ptx = os.path.join(workdir, f"kernel_w{warps}.ptx")
  cubin = os.path.join(workdir, f"kernel_w{warps}.cubin")
  with open(ttir, "w") as f:
    f.write(ir)
  subprocess.run([sys.executable, "-c", _COMPILE, ttir, str(warps), ptx], check=True)
  info = subprocess.run([_ptxas(), "-arch=sm_90a", "-v", ptx, "-o", cubin], check=True,
                        capture_output=True, text=True).stderr
  import triton
  cuobjdump = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin",
                           "cuobjdump")
  if not os.path.exists(cuobjdump):
    cuobjdump = shutil.which("cuobjdump")
  text = subprocess.run([cuobjdump, "-sass", cubin], check=True, capture_output=True,
                        text=True).stdout
  ins = []
  for line in text.splitlines():
    mt = re.match(r"\s*/\*([0-9a-f]{4,})\*/\s+(.*?);", line)
    if mt:
      ins.append((int(mt.group(1), 16), mt.group(2).strip()))
  return info, ins


def loops(ins):
  """[(start, end)] instruction index ranges closed by a backward branch."""
  index = {a: i for i, (a, _) in enumerate(ins)}
  out = []
  for i, (a, txt) in enumerate(ins):
    mt = re.search(r"BRA (0x[0-9a-f]+)", txt)
    if mt and int(mt.group(1), 16) < a and int(mt.group(1), 16) in index:
      out.append((index[int(mt.group(1), 16)], i))
  return out


def estimate(ins, trips, iterations: int):
  """Static per-thread instruction count of one solve, and the loop sizes found.

  The largest loop is the interior point step. The loops inside it, and those before it (the
  initialization), are taken in program order to be the sweeps of H's tiles and then of F, with
  `trips` pivots each (a sweep LLVM unrolled has no loop and is counted as straight code).
  """
  found = loops(ins)
  size = lambda r: r[1] - r[0] + 1
  outer = max(found, key=size)
  inner = sorted(r for r in found if outer[0] < r[0] and r[1] < outer[1])
  before = sorted(r for r in found if r[1] < outer[0])

  def expand(rs):  # extra dynamic count of the loops rs (their code is counted once already)
    if len(rs) > len(trips):
      raise ValueError(f"{len(rs)} loops for {len(trips)} sweeps: cannot assign trip counts")
    return sum((t - 1) * size(r) for t, r in zip(trips, rs))

  step = size(outer) + expand(inner)
  init = len(ins) - size(outer) + expand(before)
  return init + iterations * step, dict(sweep=[size(r) for r in inner], step=size(outer))


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--sizes", nargs="+", default=["42,6,72", "28,6,44"], help="n,m,p per QP")
  ap.add_argument("--warps", default="4,8")
  ap.add_argument("--iterations", type=int, default=20)
  ap.add_argument("--tiling", default=dense_ip.TILING, help="comma list of tilings: split, pow2")
  args = ap.parse_args()
  print("| n,m,p | tiles n / p | warps | regs | spill st/ld B | sweep pivot instrs | "
        "step instrs | warp-instrs per QP |")
  print("|---|---|---|---|---|---|---|---|")
  with tempfile.TemporaryDirectory() as tmp:
    for size in args.sizes:
      n, m, p = (int(v) for v in size.split(","))
      combos = [(t, int(w)) for t in args.tiling.split(",") for w in args.warps.split(",")]
      for tiling, warps in combos:
        ir = triton_ir(n, m, p, args.iterations, tiling)
        lay = dense_ip.layout_for(n, m, p, tiling)
        info, ins = sass(ir, warps, tmp)
        regs = re.search(r"Used (\d+) registers", info).group(1)
        spill = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", info)
        total, parts = estimate(ins, lay.n_real + (m,), args.iterations)
        tiles = f"{'+'.join(map(str, lay.n_tiles))} / {'+'.join(map(str, lay.p_tiles))}"
        print(f"| {size} | {tiles} | {warps} | {regs} | {spill.group(1)}/{spill.group(2)} | "
              f"{parts['sweep']} | {parts['step']} | {warps * total:,} |", flush=True)


if __name__ == "__main__":
  main()
