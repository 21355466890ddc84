"""Whole-body QP: accuracy on states sampled from walking, batched throughput, single-solve latency.

    python benchmarks/wbc.py --robots kangaroo,h1_2,bruce --batches 1024,4096,16384 \
        --states 1000 [--iterations 10,15,20] [--solver qpax,dense,pallas] [--out table.md]

For each robot it
  1. walks 10 s in C MuJoCo with the controller and samples `--states` control ticks
     (dynamics + references),
  2. solves each sampled QP in float32 (the production path) with each `--solver`, and in float64
     with qpax (the reference, `--ref-iterations` steps, default the same count), and reports the
     torque error |τ32 − τ64|∞ / |τ64|∞ (max, p99, mean), with PIQP in float64 on a subset,
  3. times `jit(vmap(control))` at each batch size (states tiled to the batch) for each solver,
     steady state only (compile time reported apart), as QPs per second,
  4. times one solve at batch 1 (the CPU latency), next to PIQP on the same QP.

Solvers (`wbc_jax.qp.solve`): "qpax" (default), "dense" (`wbc_jax.dense_ip` in XLA) and "pallas"
(`wbc_jax.dense_ip` as one fused Pallas kernel; interpreted, and so slow, off a GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import robots
from wbc_jax import batch
from wbc_jax import controller
from wbc_jax import qp as qplib
from wbc_jax import walking


def sample_states(robot_name: str, n: int, seconds: float = 10.0, seed: int = 0):
  """(dyn_batch, ref_batch) of n control ticks of a walk (numpy float64, leading axis n)."""
  robot = robots.load(robot_name)
  ctl = walking.WalkingController.for_robot(robot)
  schedule = walking.parse_commands("0.2,0,0;3:0.1,0.05,0.2;6:0,0,0;8:0.2,-0.05,-0.2")
  dyns, refs = [], []

  def record(dyn, r):
    dyns.append(dyn)
    refs.append(jax.tree.map(np.asarray, walking.task_references(r)))

  walking.run_mujoco(robot, ctl, schedule, seconds, on_tick=record)
  rng = np.random.default_rng(seed)
  idx = rng.choice(len(dyns), size=n, replace=len(dyns) < n)
  stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *[xs[i] for i in idx])
  return robot, ctl.wbc_cfg, stack(dyns), stack(refs)


def _cast(tree, dtype):
  return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)


# `jit` of the controller over a leading batch axis. On a CPU, qpax solves run through `lax.map` in
# chunks of `batch.CPU_QPAX_MAX_BATCH` (8): one large `vmap` of them can deadlock jaxlib's CPU
# LAPACK kernels on a small thread pool (`wbc_jax.qp.resolve_solver`).
_map_control = batch.batched_control


def reference64(cfg, dyn, ref, piqp_subset=50):
  """qpax float64 torques (the reference), its fallbacks, and PIQP's worst deviation from them."""
  cfg64 = dataclasses.replace(cfg, qp_solver="qpax")
  with jax.enable_x64(True):
    tau64, diag64 = _map_control(cfg64)(_cast(dyn, jnp.float64), _cast(ref, jnp.float64))
    tau64 = np.asarray(tau64)
    fallback64 = np.asarray(diag64.fallback)
    build = jax.jit(lambda d, r: controller.build_qp(d, r, cfg64)[0])
    piqp_err = []
    try:
      import piqp
      for i in range(min(piqp_subset, tau64.shape[0])):
        di = jax.tree.map(lambda a: jnp.asarray(a[i], jnp.float64), dyn)
        ri = jax.tree.map(lambda a: jnp.asarray(a[i], jnp.float64), ref)
        x = _piqp(build(di, ri))
        t_p = np.asarray(controller.torques_from_solution(di, cfg64, jnp.asarray(x)))
        if not bool(fallback64[i]):
          piqp_err.append(np.abs(t_p - tau64[i]).max() / max(np.abs(tau64[i]).max(), 1e-9))
    except ImportError:
      pass
  return tau64, fallback64, float(max(piqp_err)) if piqp_err else float("nan")


def accuracy(cfg, dyn, ref, tau64, fallback64):
  """Relative torque error of the float32 controller (with `cfg.qp_solver`) against `tau64`."""
  tau32, diag32 = _map_control(cfg)(_cast(dyn, jnp.float32), _cast(ref, jnp.float32))
  tau32 = np.asarray(tau32)
  ok = ~fallback64 & ~np.asarray(diag32.fallback)
  rel = np.abs(tau32 - tau64).max(axis=1) / np.maximum(np.abs(tau64).max(axis=1), 1e-9)
  rel = rel[ok]
  return dict(n=int(ok.sum()), fallback32=int(np.asarray(diag32.fallback).sum()),
              max=float(rel.max()), p99=float(np.percentile(rel, 99)), mean=float(rel.mean()))


def _piqp(problem):
  import piqp
  s = piqp.DenseSolver()
  s.settings.eps_abs = 1e-9
  s.settings.eps_rel = 1e-9
  a = [np.asarray(x, np.float64) for x in problem]
  s.setup(np.asfortranarray(a[0]), a[1], np.asfortranarray(a[2]), a[3], np.asfortranarray(a[4]),
          None, a[5])
  s.solve()
  return np.asarray(s.result.x)


def piqp_latency(cfg, dyn, ref, n=200):
  n = min(n, jax.tree.leaves(dyn)[0].shape[0])
  """Mean PIQP setup+solve time (s) on n sampled QPs (float64), as the paper runs it."""
  import piqp
  with jax.enable_x64(True):
    build = jax.jit(lambda d, r: controller.build_qp(d, r, cfg)[0])
    problems = [jax.tree.map(np.asarray, build(jax.tree.map(lambda a: jnp.asarray(a[i]), dyn),
                                                jax.tree.map(lambda a: jnp.asarray(a[i]), ref)))
                for i in range(n)]
  t0 = time.perf_counter()
  for p in problems:
    s = piqp.DenseSolver()
    a = [np.asarray(x, np.float64) for x in p]
    s.setup(np.asfortranarray(a[0]), a[1], np.asfortranarray(a[2]), a[3], np.asfortranarray(a[4]),
            None, a[5])
    s.solve()
  return (time.perf_counter() - t0) / n


def throughput(cfg, dyn, ref, batch: int, repeats: int = 10):
  n = jax.tree.leaves(dyn)[0].shape[0]
  idx = np.arange(batch) % n
  d = _cast(jax.tree.map(lambda a: a[idx], dyn), jnp.float32)
  r = _cast(jax.tree.map(lambda a: a[idx], ref), jnp.float32)
  if batch == 1:
    d = jax.tree.map(lambda a: a[0], d)
    r = jax.tree.map(lambda a: a[0], r)
    f = jax.jit(lambda d, r: controller.control(d, r, cfg)[0])
  else:
    f = jax.jit(jax.vmap(lambda d, r: controller.control(d, r, cfg)[0]))
  t0 = time.perf_counter()
  jax.block_until_ready(f(d, r))
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(repeats):
    out = f(d, r)
  jax.block_until_ready(out)
  dt = (time.perf_counter() - t0) / repeats
  return compile_s, dt, batch / dt


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robots", default="kangaroo,h1_2,bruce")
  ap.add_argument("--batches", default="1,1024,4096")
  ap.add_argument("--states", type=int, default=1000)
  ap.add_argument("--iterations", default=None,
                  help="override the solvers' iterations (a comma list runs each, same states)")
  ap.add_argument("--ref-iterations", type=int, default=None,
                  help="iterations of the float64 qpax reference (default: the solvers')")
  ap.add_argument("--solver", default="qpax",
                  help="comma list of QP solvers to compare: qpax, dense, pallas")
  ap.add_argument("--contact-model", default=None, choices=("points", "wrench"),
                  help="the WBC's contact force model (default: the robot's; wrench for flat "
                       "feet, points for line feet)")
  ap.add_argument("--repeats", type=int, default=10)
  ap.add_argument("--no-piqp", action="store_true")
  ap.add_argument("--out")
  args = ap.parse_args()
  solvers = args.solver.split(",")
  for solver in solvers:
    if solver not in qplib.SOLVERS:
      ap.error(f"unknown solver {solver!r}; expected one of {qplib.SOLVERS}")
  batches = [int(x) for x in args.batches.split(",") if x]  # "" : accuracy only
  dev = jax.devices()[0]
  lines = [f"Device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}", "",
           "| robot | solver | n vars | iters | batch | compile s | step ms | QPs/s |",
           "|---|---|---|---|---|---|---|---|"]
  acc_lines = ["| robot | solver | iters | ref iters | states | f32 fallbacks | max rel err | "
               "p99 | mean | PIQP vs qpax f64 |", "|---|---|---|---|---|---|---|---|---|---|"]
  lat_lines = ["| robot | solver | f32 batch-1 ms | PIQP ms (setup+solve) |", "|---|---|---|---|"]
  budgets = [int(x) for x in args.iterations.split(",")] if args.iterations else [None]
  for name, budget in [(r, b) for r in args.robots.split(",") for b in budgets]:
    if budget == budgets[0]:  # sample once per robot
      robot, cfg0, dyn, ref = sample_states(name, args.states)
    cfg = cfg0 if budget is None else dataclasses.replace(cfg0, iterations=budget)
    if args.contact_model:
      cfg = dataclasses.replace(cfg, contact_model=args.contact_model)
    ref_cfg = dataclasses.replace(cfg, iterations=args.ref_iterations or cfg.iterations)
    nvars = robot.nv + (12 if cfg.contact_model == "wrench" else 3 * robot.contact_site_ids.size)
    tau64, fallback64, piqp_err = reference64(ref_cfg, dyn, ref,
                                              piqp_subset=0 if args.no_piqp else 50)
    piqp_ms = None if args.no_piqp else 1e3 * piqp_latency(cfg, dyn, ref)
    for solver in solvers:
      scfg = dataclasses.replace(cfg, qp_solver=solver)
      try:
        a = accuracy(scfg, dyn, ref, tau64, fallback64)
      except Exception as e:  # one solver failing to build or run must not hide the others
        msg = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
        acc_lines.append(f"| {name} | {solver} | error: {msg} |")
        print(acc_lines[-1], flush=True)
        continue
      acc_lines.append(f"| {name} | {solver} | {cfg.iterations} | {ref_cfg.iterations} | "
                       f"{a['n']} | {a['fallback32']} | {a['max']:.2e} | {a['p99']:.2e} | "
                       f"{a['mean']:.2e} | {piqp_err:.2e} |")
      print(acc_lines[-1], flush=True)
      lat = None
      for b in batches:
        c, dt, qps = throughput(scfg, dyn, ref, b, args.repeats)
        lines.append(f"| {name} | {solver} | {nvars} | {cfg.iterations} | {b} | {c:.1f} | "
                     f"{1e3 * dt:.3f} | {qps:,.0f} |")
        print(lines[-1], flush=True)
        if b == 1:
          lat = 1e3 * dt
      lat_lines.append(f"| {name} | {solver} | {'-' if lat is None else f'{lat:.3f}'} | "
                       f"{'-' if piqp_ms is None else f'{piqp_ms:.3f}'} |")
  title = "Torque error of float32 against float64 qpax (states from walking):"
  text = "\n".join(lines + ["", title, ""] + acc_lines + ["", "Single-solve latency:", ""]
                   + lat_lines)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")


if __name__ == "__main__":
  main()
