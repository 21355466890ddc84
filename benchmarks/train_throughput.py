"""Training throughput against the env alone, at the same batch, in one process.

    python benchmarks/train_throughput.py --robot kangaroo --num-envs 4096,8192 [--updates 5] \
        [--method bor] [--set key=value ...] [--out table.md]

For each batch B (the other hyperparameters are the robot's `train.run` defaults on this backend,
then `--set`'s):
  - env alone: `unroll_length` steps of the wrapped training env (auto-reset, time limit) with a
    zero action, as one jitted scan;
  - training: whole updates (`PPO.rollout_step` then `PPO.update_step`, as `train.run` runs them),
    steady state after one warm-up update, with the rollout (env + policy forward + action noise)
    and the update (GAE, every epoch of truncated BPTT through the LSTM and the critic, Adam, the
    normalizer) timed apart.
Control steps are policy steps: num_envs x unroll_length per update. Compile times are reported
apart from the throughput (with JAX's persistent cache, if `JAX_COMPILATION_CACHE_DIR` is set,
they are cache loads on a second run).
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Dict, List

import jax
import jax.numpy as jnp

from train import envs
from train import ppo as ppo_lib
from train import run as run_lib
from train import trainer


def make_training(robot: str, num_envs: int, method: str, overrides: Dict[str, Any]):
  """(cfg, env, ppo, ts): `train.run`'s config for this batch with `overrides`, its env, `PPO`
  and first training state."""
  cfg = run_lib.default_config(robot, method, {"num_envs": num_envs, **overrides})
  env = envs.make(cfg.robot, cfg.env, residual=cfg.residual)
  ppo = ppo_lib.make_ppo(env, cfg)
  return cfg, env, ppo, ppo.init(jax.random.PRNGKey(cfg.seed))


def bench(robot: str, num_envs: int, updates: int, method: str,
          overrides: Dict[str, Any]) -> Dict[str, float]:
  cfg, env, ppo, ts = make_training(robot, num_envs, method, overrides)
  rs = ppo.reset(jax.random.PRNGKey(cfg.seed + 1))
  zeros = jnp.zeros((num_envs, env.action_size))

  def env_alone(state):
    return jax.lax.scan(lambda s, _: (ppo.env.step(s, zeros), None), state, None,
                        length=cfg.unroll_length)[0]

  t0 = time.perf_counter()
  env_c = jax.jit(env_alone).lower(rs.env_state).compile()
  env_compile = time.perf_counter() - t0
  state = jax.block_until_ready(env_c(rs.env_state))
  t0 = time.perf_counter()
  for _ in range(updates):
    state = env_c(state)
  jax.block_until_ready(state)
  env_s = (time.perf_counter() - t0) / updates

  t0 = time.perf_counter()
  rollout_c, update_c = trainer.compile_steps(ppo, ts, rs)
  train_compile = time.perf_counter() - t0
  roll, upd = [], []
  for i in range(updates + 1):
    t0 = time.perf_counter()
    rollout, rs, stats = rollout_c(ts, rs)
    jax.block_until_ready(rollout)
    t1 = time.perf_counter()
    ts, metrics = update_c(ts, rollout, stats)
    jax.block_until_ready(metrics)
    t2 = time.perf_counter()
    if i:  # the first update warms up
      roll.append(t1 - t0)
      upd.append(t2 - t1)
  steps = num_envs * cfg.unroll_length
  rollout_s, update_s = sum(roll) / updates, sum(upd) / updates
  return {"robot": robot, "num_envs": num_envs, "unroll": cfg.unroll_length,
          "minibatches": cfg.num_minibatches, "epochs": cfg.num_updates_per_batch,
          "env_steps_per_s": steps / env_s, "train_steps_per_s": steps / (rollout_s + update_s),
          "env_ms": 1e3 * env_s, "rollout_ms": 1e3 * rollout_s, "update_ms": 1e3 * update_s,
          "env_compile_s": env_compile, "train_compile_s": train_compile,
          "loss": float(metrics["loss/total"])}


def table(rows: List[Dict[str, Any]], header: str) -> str:
  out = [header, "",
         "| robot | envs | T | minibatches x epochs | env alone steps/s | training steps/s | "
         "training / env | env ms | rollout ms (policy) | update ms | compile s (env, train) |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    out.append(
        f"| {r['robot']} | {r['num_envs']} | {r['unroll']} | {r['minibatches']} x {r['epochs']} | "
        f"{r['env_steps_per_s']:,.0f} | {r['train_steps_per_s']:,.0f} | "
        f"{r['train_steps_per_s'] / r['env_steps_per_s']:.0%} | {r['env_ms']:.0f} | "
        f"{r['rollout_ms']:.0f} ({r['rollout_ms'] - r['env_ms']:+.0f}) | {r['update_ms']:.0f} | "
        f"{r['env_compile_s']:.0f}, {r['train_compile_s']:.0f} |")
  return "\n".join(out)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default="kangaroo")
  ap.add_argument("--num-envs", default="4096", help="comma-separated batches")
  ap.add_argument("--updates", type=int, default=5, help="timed updates (after one warm-up)")
  ap.add_argument("--method", default="bor", choices=sorted(ppo_lib.METHODS))
  ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
  ap.add_argument("--out", help="also write the table here")
  args = ap.parse_args()
  overrides = dict(item.split("=", 1) for item in args.set)
  rows = []
  for b in (int(x) for x in args.num_envs.split(",")):
    rows.append(bench(args.robot, b, args.updates, args.method, overrides))
    print(rows[-1], flush=True)
  dev = jax.devices()[0]
  text = table(rows, f"Training throughput on {dev.device_kind} ({dev.platform}), {args.method}, "
               f"sets {args.set or 'none'}")
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")


if __name__ == "__main__":
  main()
