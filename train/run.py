"""Command line training.

  python -m train.run --robot NAME --method {bor,or,resrl,il} --num-envs N --num-timesteps T \
      --seed S --out DIR [--resume] [--beta B] [--set key=value ...]

Writes into DIR:
  config.json         the resolved `PPOConfig`
  metrics.jsonl       one JSON object per update
  tb/                 TensorBoard scalars (tensorboardX)
  checkpoints/<step>/ orbax checkpoints every `checkpoint_every` updates and at the end
  export/             params.msgpack + config.json for `train.networks.load_exported`
  exports/<step>/     the same for the policy of every checkpoint (for `train.evaluate
                      --checkpoint DIR/exports/<step>`, e.g. to evaluate the learning curve)

`--set` takes any config field, dotted for nested ones: `--set unroll_length=16
--set network.lstm_sizes=64,64 --set env_kwargs.beta=0.5`. With `--resume` the saved config is the
base and the flags given on this command line override it (typically a larger --num-timesteps).

Several GPUs (docs/multi_gpu.md): `--devices all` (or N) splits the --num-envs envs over that many
local devices and averages the gradients; the result is the same as on one device up to float
rounding. `--devices` is not part of the config: a run may resume on another device count.
Several hosts: start the same command on every host with `--distributed`, which calls
`jax.distributed.initialize()` first (`ppo.initialize_distributed`): it reads
JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID, or
detects SLURM / Open MPI / Kubernetes clusters. Then
--num-envs is the global batch over all processes x local devices, and only process 0 writes
metrics, TensorBoard, config.json and the export (checkpoints are written by all, via orbax).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any, Dict, List, Optional

import jax

from train import checkpoint
from train import env as env_lib
from train import envs
from train import networks as networks_lib
from train import ppo as ppo_lib


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m train.run", description=__doc__.split("\n")[0])
  p.add_argument("--robot", required=True, help="env name for train.envs.make")
  p.add_argument("--method", choices=sorted(ppo_lib.METHODS), default=None,
                 help="preset (default bor)")
  p.add_argument("--num-envs", type=int, default=None)
  p.add_argument("--num-timesteps", type=int, default=None)
  p.add_argument("--seed", type=int, default=None)
  p.add_argument("--out", required=True, help="run directory")
  p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
  p.add_argument("--beta", type=float, default=None, help="randomization strength (env kwarg)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override any config field (repeatable)")
  p.add_argument("--devices", default="1", metavar="all|N",
                 help="local devices to train on, data-parallel (default 1)")
  p.add_argument("--distributed", action="store_true",
                 help="multi-host: call jax.distributed.initialize() first (JAX_COORDINATOR_ADDRESS, "
                      "JAX_NUM_PROCESSES, JAX_PROCESS_ID, or SLURM/MPI auto-detection)")
  args = p.parse_args(argv)
  if args.devices.strip().lower() != "all" and not args.devices.strip().isdigit():
    p.error(f"--devices expects 'all' or a positive integer, got {args.devices!r}")
  return args


def resolve_config(args: argparse.Namespace) -> ppo_lib.PPOConfig:
  """Preset (or the saved config on --resume) + named flags + --set overrides."""
  overrides: Dict[str, Any] = {"robot": args.robot}
  for flag, key in (("num_envs", "num_envs"), ("num_timesteps", "num_timesteps"),
                    ("seed", "seed")):
    if getattr(args, flag) is not None:
      overrides[key] = getattr(args, flag)
  if args.beta is not None:
    overrides["env_kwargs.beta"] = args.beta
  for item in args.set:
    key, sep, value = item.partition("=")
    if not sep:
      raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
    overrides[key.strip()] = value
  saved = os.path.join(args.out, "config.json")
  if args.resume and os.path.exists(saved):
    with open(saved) as f:
      cfg = ppo_lib.config_from_dict(json.load(f))
    if args.method is not None and args.method != cfg.method:
      raise SystemExit(f"--method {args.method} differs from the saved run's {cfg.method}")
    return ppo_lib.with_overrides(cfg, overrides)
  # The env's recommended settings, then the user's flags on top.
  return ppo_lib.make_config(args.method or "bor", **{**envs.ppo_defaults(args.robot), **overrides})


def _format(m: Dict[str, float]) -> str:
  return (f"update {m['update']:5d} | steps {m['env_steps']:>11,d} | "
          f"{m['steps_per_second']:>9,.0f} steps/s | return {m['episode/return']:8.3f} | "
          f"success {m['episode/success']:5.2f} | loss {m['loss/total']:8.4f} "
          f"(policy {m['loss/policy']:7.4f} value {m['loss/value']:8.4f} "
          f"entropy {m['loss/entropy']:7.3f} sup {m['loss/sup']:8.4f})"
          + (f" | eval@{m['eval/env_steps']:,}: success {m['eval/success']:.2f}, return "
             f"{m['eval/return']:.1f}" if "eval/success" in m else ""))


def _truncate_metrics(path: str, max_step: int) -> None:
  """Drops metrics lines written after the checkpoint being resumed from."""
  if not os.path.exists(path):
    return
  with open(path) as f:
    lines = [l for l in f if l.strip() and json.loads(l)["env_steps"] <= max_step]
  with open(path, "w") as f:
    f.writelines(lines)


def main(argv: Optional[List[str]] = None) -> int:
  args = parse_args(argv)
  if args.distributed:
    # Must precede any use of a device; coordinator and rank come from the environment.
    ppo_lib.initialize_distributed()
  is_main = jax.process_index() == 0
  cfg = resolve_config(args)
  try:
    devices = ppo_lib.resolve_devices(args.devices)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  os.makedirs(args.out, exist_ok=True)
  config_dict = ppo_lib.config_to_dict(cfg)
  if is_main:
    with open(os.path.join(args.out, "config.json"), "w") as f:
      json.dump(config_dict, f, indent=2)

  try:
    env = envs.make(cfg.robot, residual=cfg.residual, **cfg.env_kwargs)
  except KeyError as e:
    raise SystemExit(f"error: {e.args[0]}") from None
  try:
    ppo = ppo_lib.make_ppo(env, cfg, devices)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  initial_state = None
  metrics_path = os.path.join(args.out, "metrics.jsonl")
  if args.resume and checkpoint.latest_step(args.out) is not None:
    target = ppo.init(jax.random.PRNGKey(cfg.seed))
    initial_state, _ = checkpoint.restore(args.out, target)
    step = int(initial_state.env_steps)
    if is_main:
      _truncate_metrics(metrics_path, step)
    print(f"resumed from {args.out}/checkpoints/{step} "
          f"(update {int(initial_state.update_steps)})", flush=True)
  elif is_main and os.path.exists(metrics_path):
    os.remove(metrics_path)

  from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
  writer = SummaryWriter(os.path.join(args.out, "tb")) if is_main else None
  metrics_file = open(metrics_path, "a") if is_main else None

  def progress(step: int, metrics: Dict[str, float]) -> None:
    if not is_main:
      return
    print(_format(metrics), flush=True)
    # NaN (no episode finished yet) is written as null, keeping each line strict JSON.
    finite = {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
    metrics_file.write(json.dumps(finite) + "\n")
    metrics_file.flush()
    for k, v in finite.items():
      if v is not None:
        writer.add_scalar(k, v, step)

  def export(ts, directory: str) -> None:
    networks_lib.export_policy(
        directory, ppo.networks, ts.params["policy"], ts.normalizer["state"],
        cfg.normalize_observations,
        extra_config={"robot": cfg.robot, "method": cfg.method, "residual": cfg.residual,
                      "env_steps": int(ts.env_steps),
                      "env": env_lib.policy_settings(getattr(env, "unwrapped", env))})

  def save(ts) -> None:
    checkpoint.save(args.out, ts, config_dict)
    if is_main:  # the policy alone (a few MB), for evaluating the learning curve afterwards
      export(ts, os.path.join(args.out, "exports", str(int(ts.env_steps))))

  if is_main:
    where = (f" on {len(devices)} devices ({jax.process_count()} process(es) x "
             f"{len(devices) // jax.process_count()}, {cfg.num_envs // len(devices)} envs each)"
             if len(devices) > 1 else "")
    print(f"training {cfg.robot} with {cfg.method}: {cfg.num_envs} envs x {cfg.unroll_length} "
          f"steps per update, to {cfg.num_timesteps:,} steps{where}", flush=True)
  try:
    result = ppo_lib.train(env, cfg, initial_state=initial_state, progress_fn=progress,
                           checkpoint_fn=save, ppo=ppo)
  finally:
    if is_main:
      metrics_file.close()
      writer.close()
  ts = result.training_state
  if not is_main:
    return 0
  export(ts, os.path.join(args.out, "export"))
  print(f"done: {int(ts.env_steps):,} steps; exported policy to {args.out}/export", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
