"""Data-parallel scaling of PPO training: control steps per second on 1, 2, 4, 8 devices.

    python benchmarks/scaling.py --robot h1_2 --envs-per-device 4096 [--counts 1,2,4,8]
        [--updates 5] [--set key=value ...] [--out table.md]

Weak scaling: every device steps the same `--envs-per-device` envs, so the global batch is
devices x envs-per-device (the other hyperparameters are the preset's, or --set's). A row times
whole `training_step`s (rollout + all epochs of SGD + the all-gather and gradient all-reduce),
steady state after one warm-up update (compile reported apart). Counts above
`jax.local_device_count()` are skipped. Control steps are policy steps (num_envs x unroll_length
per update; env steps are action_repeat times more).

Efficiency = steps/s on N devices / (N x steps/s on 1 device); 1 device is the default
single-device code path.

CPU check with virtual devices (numbers mean nothing, the code path is the multi-GPU one):

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/scaling.py \\
        --robot point_mass_oracle --envs-per-device 8 --updates 2 --set unroll_length=8 \\
        --set network.lstm_sizes=16,16
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Dict, List

import jax

from train import envs
from train import parallel
from train import ppo as ppo_lib


def bench(robot: str, num_devices: int, envs_per_device: int, updates: int, method: str,
          overrides: Dict[str, Any]) -> Dict[str, float]:
  """Times `updates` training steps on `num_devices` local devices (of every process)."""
  cfg = ppo_lib.make_config(method, robot=robot, num_envs=num_devices * envs_per_device,
                            **overrides)
  env = envs.make(cfg.robot, cfg.env, residual=cfg.residual)
  ppo = ppo_lib.make_ppo(env, cfg, parallel.resolve_devices(num_devices))
  ts = ppo.init(jax.random.PRNGKey(cfg.seed))
  rs = ppo.reset(jax.random.PRNGKey(cfg.seed + 1))
  t0 = time.perf_counter()
  ts, rs, metrics = ppo.training_step(ts, rs)
  jax.block_until_ready((ts, rs, metrics))
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(updates):
    ts, rs, metrics = ppo.training_step(ts, rs)
  jax.block_until_ready((ts, rs, metrics))
  per_update = (time.perf_counter() - t0) / updates
  control_steps = cfg.num_envs * cfg.unroll_length
  return {"devices": num_devices * jax.process_count(), "num_envs": cfg.num_envs,
          "steps_per_s": control_steps / per_update, "s_per_update": per_update,
          "compile_s": compile_s, "loss": float(metrics["loss/total"])}


def table(rows: List[Dict[str, float]], header: str) -> str:
  base = rows[0]["steps_per_s"] / rows[0]["devices"] if rows else float("nan")
  lines = [header, "",
           "| devices | global envs | control steps/s | speedup | efficiency | s/update | compile s |",
           "|---:|---:|---:|---:|---:|---:|---:|"]
  for r in rows:
    speedup = r["steps_per_s"] / rows[0]["steps_per_s"]
    eff = r["steps_per_s"] / (base * r["devices"])
    lines.append(f"| {r['devices']} | {r['num_envs']:,} | {r['steps_per_s']:,.0f} | "
                 f"{speedup:.2f}x | {eff:.0%} | {r['s_per_update']:.3f} | {r['compile_s']:.1f} |")
  return "\n".join(lines)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--robot", default="point_mass_oracle")
  p.add_argument("--method", default="bor", choices=sorted(ppo_lib.METHODS))
  p.add_argument("--envs-per-device", type=int, default=4096)
  p.add_argument("--counts", default="1,2,4,8", help="local device counts to time")
  p.add_argument("--updates", type=int, default=5, help="timed updates per count")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="config override, as in train.run (repeatable)")
  p.add_argument("--distributed", action="store_true",
                 help="call jax.distributed.initialize() first (multi-host)")
  p.add_argument("--out", default=None, help="also write the table (markdown) here")
  args = p.parse_args()
  if args.distributed:
    parallel.initialize_distributed()
  overrides = dict(item.split("=", 1) for item in args.set)
  available = jax.local_device_count()
  counts = [int(c) for c in args.counts.split(",") if c.strip()]
  rows = []
  for n in counts:
    if n > available:
      print(f"skip {n} devices: {available} local device(s)", flush=True)
      continue
    r = bench(args.robot, n, args.envs_per_device, args.updates, args.method, overrides)
    print(f"{r['devices']} devices: {r['steps_per_s']:,.0f} control steps/s "
          f"({r['s_per_update']:.3f} s/update, compile {r['compile_s']:.1f} s)", flush=True)
    rows.append(r)
  dev = jax.local_devices()[0]
  header = (f"PPO training scaling: {args.robot}, {args.method}, {args.envs_per_device} envs per "
            f"device, {jax.process_count()} process(es), {dev.platform} "
            f"({getattr(dev, 'device_kind', '')}), jax {jax.__version__}")
  text = table(rows, header)
  if jax.process_index() == 0:
    print(text)
    if args.out:
      with open(args.out, "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
  main()
