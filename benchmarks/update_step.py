"""The learning half of a training update alone, across variants of its settings, in one process.

    python benchmarks/update_step.py --robot kangaroo [--num-envs 8192] [--updates 5] \
        [--variant NAME:key=value ...] [--out table.md]

`PPO.update_step` (GAE, every epoch of truncated BPTT through the LSTM actor and the critic, Adam,
the normalizer) runs on one synthetic rollout of the shapes that `PPO.rollout_step` returns at
`train.run`'s defaults for that batch: observations, actions and targets are random normals,
episode starts fall with probability 1/200 per step. No env step is compiled (the shapes come
from `jax.eval_shape`), so each variant costs its update's compile alone. The first variant,
`defaults`, is `train.run`'s settings; each `--variant NAME:key=value` adds an override (as
`train.run --set` takes it) to variant NAME, on top of them (repeat it for more keys). The times
are steady state (one warm-up call first) and apart from the compile; XLA flags (`XLA_FLAGS`) are
set per process, so compare flags by running the script once per setting.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any, Dict, List, Tuple

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import train_throughput  # pylint: disable=g-import-not-at-top  (beside this script)
from train import config as config_lib
from train import ppo as ppo_lib
from train import run as run_lib


def synthetic_rollout(ppo: ppo_lib.PPO, ts: ppo_lib.TrainingState, key: jax.Array):
  """A rollout (and its stats) of `rollout_step`'s shapes, filled with random values."""
  rs = jax.eval_shape(ppo.reset, jax.random.PRNGKey(0))
  rollout, _, stats = jax.eval_shape(ppo.rollout_step, ts, rs)
  leaves, treedef = jax.tree.flatten(rollout)
  keys = jax.random.split(key, len(leaves))

  def fill(k, x):
    if jnp.issubdtype(x.dtype, jnp.floating):
      return 0.1 * jax.random.normal(k, x.shape, x.dtype)
    return jnp.zeros(x.shape, x.dtype)

  rollout = jax.tree.unflatten(treedef, [fill(k, x) for k, x in zip(keys, leaves)])
  t = rollout.transitions
  start = (jax.random.uniform(key, t.episode_start.shape) < 1 / 200).astype(t.episode_start.dtype)
  rollout = rollout._replace(transitions=t._replace(
      episode_start=start, termination=jnp.zeros_like(t.termination),
      truncation=start, behavior_log_prob=jnp.full_like(t.behavior_log_prob, -3.0)))
  stats = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), stats)
  return ppo.place(rollout), ppo.place(stats)


def bench(robot: str, num_envs: int, updates: int, method: str,
          overrides: Dict[str, Any]) -> Dict[str, Any]:
  cfg, _, ppo, ts = train_throughput.make_training(robot, num_envs, method, overrides)
  rollout, stats = synthetic_rollout(ppo, ts, jax.random.PRNGKey(cfg.seed + 1))
  t0 = time.perf_counter()
  update = ppo.update_step.lower(ts, rollout, stats).compile()
  compile_s = time.perf_counter() - t0
  ts, metrics = update(ts, rollout, stats)
  jax.block_until_ready(metrics)
  t0 = time.perf_counter()
  for _ in range(updates):
    ts, metrics = update(ts, rollout, stats)
  jax.block_until_ready(metrics)
  update_s = (time.perf_counter() - t0) / updates
  adam_steps = sum(n for _, n in cfg.phases) * cfg.num_minibatches
  return {"num_envs": num_envs, "unroll": cfg.unroll_length, "minibatches": cfg.num_minibatches,
          "phases": " + ".join(f"{n} {p}" for p, n in cfg.phases), "adam_steps": adam_steps,
          "replay_unroll": cfg.replay_unroll, "update_ms": 1e3 * update_s,
          "ms_per_adam_step": 1e3 * update_s / adam_steps, "compile_s": compile_s}


def parse_variants(items: List[str]) -> List[Tuple[str, Dict[str, Any]]]:
  """["NAME:key=value", ...] -> [(NAME, {key: value, ...}), ...], in order of first mention."""
  out: Dict[str, Dict[str, Any]] = {}
  for text in items:
    name, sep, body = text.partition(":")
    key, eq, value = body.partition("=")
    if not (sep and eq and name and key):
      raise SystemExit(f"error: --variant expects NAME:key=value, got {text!r}")
    out.setdefault(name, {})[key.strip()] = value
  return list(out.items())


HEADER = ("| variant | envs | T | minibatches | epochs | Adam steps | replay unroll | update ms | "
          "ms per Adam step | compile s |\n|---|---|---|---|---|---|---|---|---|---|")


def _row(name: str, r: Dict[str, Any]) -> str:
  return (f"| {name} | {r['num_envs']} | {r['unroll']} | {r['minibatches']} | {r['phases']} | "
          f"{r['adam_steps']} | {r['replay_unroll']} | {r['update_ms']:.0f} | "
          f"{r['ms_per_adam_step']:.2f} | {r['compile_s']:.1f} |")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default="kangaroo")
  ap.add_argument("--method", default="bor")
  ap.add_argument("--num-envs", type=int, default=8192)
  ap.add_argument("--updates", type=int, default=5)
  ap.add_argument("--variant", action="append", default=[], metavar="NAME:key=value")
  ap.add_argument("--out", help="also write the table here")
  args = ap.parse_args(argv)
  if args.num_envs < 1 or args.updates < 1:
    raise SystemExit("error: --num-envs and --updates must be at least 1")
  variants: List[Tuple[str, Dict[str, Any]]] = [("defaults", {})]
  variants += parse_variants(args.variant)
  for name, overrides in variants:  # every config is checked before anything compiles
    try:
      run_lib.default_config(args.robot, args.method, {"num_envs": args.num_envs, **overrides})
    except config_lib.ConfigError as e:
      raise SystemExit(f"error: --variant {name}: {e}") from None
  title = (f"Device: {jax.devices()[0].device_kind} · {args.robot} {args.method} · "
           f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
  print(title)
  print(HEADER, flush=True)
  lines = []
  for name, overrides in variants:
    lines.append(_row(name, bench(args.robot, args.num_envs, args.updates, args.method,
                                  overrides)))
    print(lines[-1], flush=True)
    if args.out:
      with open(args.out, "w") as f:
        f.write(f"{title}\n\n{HEADER}\n" + "\n".join(lines) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
