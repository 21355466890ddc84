"""Throughput of the training env (Algorithm 1) against bare MJX physics, with its time split.

    python benchmarks/env.py --robots h1_2 --batches 1024,4096,16384 [--out table.md]

For each robot and batch size it times, steady state (compile reported apart):
  * the full env step (`jax.vmap(env.step)`), in control steps per second;
  * bare MJX physics of the same model and batch: 5 `mjx.step`s (one control period) on the
    nominal model, and on each env's randomized model ("physics ms (randomized)"); "env / bare"
    is against the nominal one, and the table gives both ratios;
  * the split: physics (5 substeps), planner step, base WBC (forward + dynamics + QP on the nominal
    model), oracle WBC (the same on the randomized model);
  * peak device memory per env (where the backend reports it).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import mjx_dcm
from train.envs import biped
from wbc_jax.mjx_import import mjx


def timed(f, *args, repeats=5):
  t0 = time.perf_counter()
  out = f(*args)
  jax.block_until_ready(out)
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(repeats):
    out = f(*args)
  jax.block_until_ready(out)
  return compile_s, (time.perf_counter() - t0) / repeats, out


def physics(model, d):
  """One control period of bare MJX physics: `SUBSTEPS` `mjx.step`s."""
  return jax.lax.fori_loop(0, biped.SUBSTEPS, lambda _, d: mjx.step(model, d), d)


def bench(robot: str, batch: int, repeats: int, solver: str = "qpax", iterations=None,
          contact_model=None):
  env = biped.BipedEnv(robot, biped.EnvConfig(beta=1.0, qp_solver=solver, qp_iterations=iterations,
                                              contact_model=contact_model))
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  reset = jax.jit(jax.vmap(env.reset))
  state = jax.block_until_ready(reset(keys))
  dev = jax.devices()[0]
  stats0 = dev.memory_stats() or {}
  step = jax.jit(jax.vmap(env.step))
  actions = jnp.zeros((batch, env.action_size))
  c_env, t_env, state = timed(step, state, actions, repeats=repeats)
  stats = dev.memory_stats() or {}
  peak = stats.get("peak_bytes_in_use", 0)

  models = jax.vmap(env.true_model)(state.info["model_params"])
  in_axes = jax.tree.map(lambda x: 0, models)
  # The model fields that are not randomized are shared: batch axis only where the array is.
  in_axes = jax.tree.map(lambda m, n: 0 if getattr(m, "ndim", 0) > getattr(n, "ndim", 0) else None,
                         models, env.mjx_model)

  phys_rand = jax.jit(jax.vmap(physics, in_axes=(in_axes, 0)))
  c_phys, t_phys, _ = timed(phys_rand, models, state.data, repeats=repeats)
  bare = jax.jit(jax.vmap(lambda d: physics(env.mjx_model, d)))
  c_bare, t_bare, _ = timed(bare, state.data, repeats=repeats)

  pcfg = env.walker.planner_cfg
  plan = jax.jit(jax.vmap(lambda p, c, t: mjx_dcm.step(pcfg, p, c, t)))
  times = state.info["time"] + env.dt
  c_plan, t_plan, (_, refs) = timed(plan, state.info["planner"], state.info["command"], times,
                                    repeats=repeats)

  def wbc(model, d, refs):
    dyn = env.dynamics(model, d, d.qpos, d.qvel)
    return env.tick.controller(dyn, refs, None)[0]

  base = jax.jit(jax.vmap(lambda d, r: wbc(env.mjx_model, d, r)))
  c_base, t_base, _ = timed(base, state.data, refs, repeats=repeats)
  oracle = jax.jit(jax.vmap(wbc, in_axes=(in_axes, 0, 0)))
  c_orc, t_orc, _ = timed(oracle, models, state.data, refs, repeats=repeats)
  wcfg = env.walker.wbc_cfg
  return dict(robot=robot, batch=batch, contact=wcfg.contact_model, iters=wcfg.iterations,
              env_sps=batch / t_env, env_ms=1e3 * t_env,
              env_compile=c_env, bare_sps=batch / t_bare, bare_ms=1e3 * t_bare,
              phys_ms=1e3 * t_phys, plan_ms=1e3 * t_plan, base_ms=1e3 * t_base,
              oracle_ms=1e3 * t_orc, ratio=t_bare / t_env,
              mem_per_env_kb=(peak / batch / 1024) if peak else float("nan"),
              finite=bool(jnp.all(jnp.isfinite(state.obs["state"]))),
              fallback_base=float(jnp.mean(state.metrics["qp_fallback_base"])),
              fallback_oracle=float(jnp.mean(state.metrics["qp_fallback_oracle"])))


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robots", default="h1_2")
  ap.add_argument("--batches", default="64,256")
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--solver", default="qpax", help="the WBC's QP solver (qpax, dense, pallas)")
  ap.add_argument("--iterations", type=int, default=None,
                  help="QP iterations of both WBCs (default: the robot's; 14 with the wrench "
                       "model, 20 with points)")
  ap.add_argument("--contact-model", default=None, choices=("points", "wrench"),
                  help="the WBCs' contact force model (default: the robot's; wrench for flat "
                       "feet, points for line feet)")
  ap.add_argument("--out")
  args = ap.parse_args()
  dev = jax.devices()[0]
  lines = [f"Device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}; "
           f"QP solver {args.solver}", "",
           "| robot | envs | contact model, QP iterations | env ctrl steps/s | env step ms | bare physics steps/s (5 substeps) | "
           "env / bare | physics ms (randomized) | env / randomized physics | planner ms | "
           "base WBC ms | oracle WBC ms | peak mem / env KiB | env compile s | "
           "QP fallback base / oracle |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  for robot in args.robots.split(","):
    for b in [int(x) for x in args.batches.split(",")]:
      r = bench(robot, b, args.repeats, args.solver, args.iterations, args.contact_model)
      lines.append(f"| {robot} | {b} | {r['contact']}, {r['iters']} | {r['env_sps']:,.0f} | {r['env_ms']:.2f} | "
                   f"{r['bare_sps']:,.0f} | {100 * r['ratio']:.0f}% | {r['phys_ms']:.2f} | "
                   f"{100 * r['phys_ms'] / r['env_ms']:.0f}% | "
                   f"{r['plan_ms']:.2f} | {r['base_ms']:.2f} | {r['oracle_ms']:.2f} | "
                   f"{r['mem_per_env_kb']:.0f} | {r['env_compile']:.0f} | "
                   f"{r['fallback_base']:.3f} / {r['fallback_oracle']:.3f} |")
      print(lines[-1], flush=True)
  text = "\n".join(lines)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")


if __name__ == "__main__":
  main()
