"""Command line training.

  python -m train.run --robot NAME --method {bor,or,resrl,il} --num-envs N --num-timesteps T \
      --seed S --out DIR [--resume | --overwrite] [--beta B] [--set key=value ...]

A DIR that holds a run needs --resume (continue from its newest checkpoint that restores: a
damaged newer one is moved to DIR/checkpoints.damaged/ with a warning, and a metrics line cut
short by a kill is dropped) or --overwrite (replace it). A resume keeps the robot, the method and
the networks of the saved run. A loss that is not finite stops training with an error naming the
update.

Writes into DIR:
  config.json         the resolved `PPOConfig`
  metrics.jsonl       one JSON object per update
  tb/                 TensorBoard scalars (tensorboardX)
  checkpoints/<step>/ orbax checkpoints every `checkpoint_every` updates and at the end
  export/             params.msgpack + config.json for `train.export.load_exported`
  exports/<step>/     the same for the policy of every kept checkpoint (for `train.evaluate
                      --checkpoint DIR/exports/<step>`, e.g. to evaluate the learning curve)

`--set` takes any config field, dotted for nested ones (`train.config`): PPO's, the network's, the
env's, and through the env the rewards', the randomization's, the planner's and the WBC's:
`--set unroll_length=16 --set network.lstm_sizes=64,64 --set env.beta=0.5
--set env.wbc_overrides.k_xi=1 --set env.rewards.dcm=20,10`. An unknown key or a bad value is an
error before anything compiles. The defaults are the env's on this backend (`train.params`: a few
envs on a CPU, thousands on a GPU). With `--resume` the saved config is the base and the flags
given on this command line override it (typically a larger --num-timesteps).

JAX's persistent compilation cache is on by default (`--compile-cache`, a user-level folder): a
second run of the same configuration loads its compiled programs instead of compiling them.

Several GPUs (docs/multi_gpu.md): `--devices all` (or N) splits the --num-envs envs over that many
local devices and averages the gradients; the result is the same as on one device up to float
rounding. `--devices` is not part of the config: a run may resume on another device count.
Several hosts: start the same command on every host with `--distributed`, which calls
`jax.distributed.initialize()` first (`train.parallel.initialize_distributed`): it reads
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
import shutil
import sys
import time
from typing import Any, Dict, List, Optional

import jax

from train import checkpoint
from train import config as config_lib
from train import envs
from train import export as export_lib
from train import parallel
from train import params
from train import ppo as ppo_lib
from train import trainer


DEFAULT_CACHE = os.path.join("~", ".cache", "mjx_dcm", "jax")


def compile_cache_dir(flag: Optional[str]) -> Optional[str]:
  """The persistent compilation cache folder of `--compile-cache` (None: off).

  The flag's folder, else $JAX_COMPILATION_CACHE_DIR, else `DEFAULT_CACHE`; "off" (or "none",
  "") disables the cache.
  """
  value = flag if flag is not None else os.environ.get("JAX_COMPILATION_CACHE_DIR", DEFAULT_CACHE)
  if value.strip().lower() in ("off", "none", ""):
    return None
  return os.path.abspath(os.path.expanduser(value))


def enable_compile_cache(path: Optional[str]) -> None:
  """Points JAX's persistent compilation cache at `path` (None: off) before anything compiles.

  Raises:
    SystemExit: the folder cannot be created.
  """
  if path is None:
    jax.config.update("jax_enable_compilation_cache", False)
    return
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise SystemExit(f"error: --compile-cache {path}: {e.strerror}") from None
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", path)
  # Cache every program that took a second or more to compile (JAX's default), at any size.
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m train.run", description=__doc__.split("\n")[0])
  p.add_argument("--robot", required=True, help="env name for train.envs.make ("
                 + ", ".join(envs.names()) + ") or an MJCF biped's path (.xml)")
  p.add_argument("--method", choices=sorted(ppo_lib.METHODS), default=None,
                 help="preset (default bor)")
  p.add_argument("--num-envs", type=int, default=None)
  p.add_argument("--num-timesteps", type=int, default=None)
  p.add_argument("--seed", type=int, default=None)
  p.add_argument("--out", required=True, help="run directory")
  mode = p.add_mutually_exclusive_group()
  mode.add_argument("--resume", action="store_true",
                    help="continue the run in --out from its newest intact checkpoint")
  mode.add_argument("--overwrite", action="store_true",
                    help="replace the run that --out holds (without it, such a folder is refused)")
  p.add_argument("--beta", type=float, default=None, help="randomization strength (env kwarg)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override any config field (repeatable)")
  p.add_argument("--devices", default="1", metavar="all|N",
                 help="local devices to train on, data-parallel (default 1)")
  p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                 help="JAX's persistent compilation cache (default: $JAX_COMPILATION_CACHE_DIR, "
                      f"else {DEFAULT_CACHE}); 'off' disables it")
  p.add_argument("--distributed", action="store_true",
                 help="multi-host: call jax.distributed.initialize() first (JAX_COORDINATOR_ADDRESS, "
                      "JAX_NUM_PROCESSES, JAX_PROCESS_ID, or SLURM/MPI auto-detection)")
  args = p.parse_args(argv)
  args.robot = envs.robot_name(args.robot)  # an MJCF path is recorded absolute
  if args.devices.strip().lower() != "all" and not args.devices.strip().isdigit():
    p.error(f"--devices expects 'all' or a positive integer, got {args.devices!r}")
  return args


def resolve_config(args: argparse.Namespace) -> ppo_lib.PPOConfig:
  """Preset (or the saved config on --resume) + named flags + --set overrides.

  Raises:
    SystemExit: a malformed --set, an unknown key or a bad value (one line).
  """
  overrides: Dict[str, Any] = {}
  for flag, key in (("num_envs", "num_envs"), ("num_timesteps", "num_timesteps"),
                    ("seed", "seed")):
    if getattr(args, flag) is not None:
      overrides[key] = getattr(args, flag)
  if args.beta is not None:
    overrides["env.beta"] = args.beta
  for item in args.set:
    key, sep, value = item.partition("=")
    if not sep:
      raise SystemExit(f"error: --set expects KEY=VALUE, got {item!r}")
    overrides[key.strip()] = value
  saved = os.path.join(args.out, "config.json")
  try:
    if args.resume:
      if not os.path.exists(saved):
        raise SystemExit(f"error: --resume: {args.out} holds no run (no config.json)")
      try:
        with open(saved) as f:
          saved_dict = json.load(f)
      except (OSError, ValueError) as e:
        raise SystemExit(f"error: --resume: {saved} does not read as JSON ({e})") from None
      cfg = ppo_lib.config_from_dict(saved_dict)
      if args.method is not None and args.method != cfg.method:
        raise SystemExit(f"error: --method {args.method} differs from the saved run's "
                         f"{cfg.method}")
      if args.robot != cfg.robot:
        raise SystemExit(f"error: --robot {args.robot} differs from the saved run's {cfg.robot}")
      new = config_lib.override(cfg, overrides)
      for name in RESUME_FIXED:
        if getattr(new, name) != getattr(cfg, name):
          raise SystemExit(f"error: --resume cannot change {name} (the checkpoint holds the "
                           f"saved run's); start a new run in another --out instead")
      return new
    return default_config(args.robot, args.method or "bor", overrides)
  except config_lib.ConfigError as e:
    raise SystemExit(f"error: {e}") from None


# What a checkpoint's state is built from: a resume keeps them.
RESUME_FIXED = ("robot", "method", "residual", "network", "normalize_observations",
                "learning_rate_schedule")


def default_config(robot: str, method: str, overrides: Dict[str, Any]) -> ppo_lib.PPOConfig:
  """The preset of `method`, the env's recommended settings on this JAX backend (a GPU trains
  thousands of envs, a CPU a few; `train.params`), then `overrides` (dotted keys, strings
  parsed) on top.

  Raises:
    config.ConfigError: an unknown env, key or a bad value.
  """
  defaults = params.ppo_defaults(robot, jax.default_backend())
  return ppo_lib.make_config(method, robot, **{**defaults, **overrides})


def _format(m: Dict[str, float]) -> str:
  if "update" not in m:  # an evaluation that finished after its step's update was logged
    return (f"eval@{m['eval/env_steps']:,}: success {m['eval/success']:.2f}, return "
            f"{m['eval/return']:.1f} (compiled in the background in "
            f"{m['time/first_eval_compile_s']:.0f} s)")
  return (f"update {m['update']:5d} | steps {m['env_steps']:>11,d} | "
          f"{m['steps_per_second']:>9,.0f} steps/s | return {m['episode/return']:8.3f} | "
          f"success {m['episode/success']:5.2f} | loss {m['loss/total']:8.4f} "
          f"(policy {m['loss/policy']:7.4f} value {m['loss/value']:8.4f} "
          f"entropy {m['loss/entropy']:7.3f} sup {m['loss/sup']:8.4f})"
          + (f" | eval@{m['eval/env_steps']:,}: success {m['eval/success']:.2f}, return "
             f"{m['eval/return']:.1f}" if "eval/success" in m else ""))


RUN_OUTPUTS = ("checkpoints", "exports", "export", "tb", "metrics.jsonl", "config.json")


def _earlier_run(out: str) -> List[str]:
  """What of a run `out` holds (names of `RUN_OUTPUTS`)."""
  return [n for n in RUN_OUTPUTS if os.path.exists(os.path.join(out, n))]


def _clear_earlier_run(out: str) -> None:
  """`--overwrite`: the earlier run in `out` goes (its checkpoints, exports, TensorBoard events
  and metrics), so that nothing of it can mix with the new run's."""
  found = _earlier_run(out)
  if not found:
    return
  print(f"--overwrite: replacing the earlier run in {out} ({', '.join(found)})", flush=True)
  for n in found:
    path = os.path.join(out, n)
    if os.path.isdir(path):
      shutil.rmtree(path)
    else:
      os.remove(path)


def _truncate_metrics(path: str, max_step: int) -> None:
  """Drops metrics lines written after the checkpoint being resumed from, and lines that do not
  parse (a line cut short by a kill), with a warning."""
  if not os.path.exists(path):
    return
  kept, torn = [], 0
  with open(path) as f:
    for line in f:
      if not line.strip():
        continue
      try:
        row = json.loads(line)
        step = int(row["env_steps"])
      except (ValueError, KeyError, TypeError):
        torn += 1
        continue
      if step <= max_step:
        kept.append(line if line.endswith("\n") else line + "\n")
  if torn:
    print(f"warning: dropped {torn} unreadable line(s) of {path}", file=sys.stderr, flush=True)
  with open(path, "w") as f:
    f.writelines(kept)


def _prune_exports(out: str, keep) -> None:
  """`exports/<step>` follows the checkpoints' retention: only the kept steps' policies stay."""
  root = os.path.join(out, "exports")
  if not os.path.isdir(root):
    return
  for name in os.listdir(root):
    if name.isdigit() and int(name) not in keep:
      shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def _robot_source(robot: str) -> Dict[str, Any]:
  """Where an MJCF robot came from (its file's SHA-256), for the export; {} for a named robot."""
  if not robot.endswith(".xml") or not os.path.isfile(robot):
    return {}
  import hashlib  # pylint: disable=g-import-not-at-top
  with open(robot, "rb") as f:
    return {"robot_sha256": hashlib.sha256(f.read()).hexdigest()}


def main(argv: Optional[List[str]] = None) -> int:
  t_start = time.perf_counter()
  args = parse_args(argv)
  enable_compile_cache(compile_cache_dir(args.compile_cache))
  if args.distributed:
    # Must precede any use of a device; coordinator and rank come from the environment.
    parallel.initialize_distributed()
  is_main = jax.process_index() == 0
  cfg = resolve_config(args)
  try:
    devices = parallel.resolve_devices(args.devices)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  try:
    os.makedirs(args.out, exist_ok=True)
  except OSError as e:
    raise SystemExit(f"error: --out {args.out}: {e.strerror}") from None
  if is_main and not args.resume:
    found = _earlier_run(args.out)
    if found and not args.overwrite:
      raise SystemExit(f"error: --out {args.out} holds a run ({', '.join(found)}); pass "
                       "--resume to continue it or --overwrite to replace it")
    _clear_earlier_run(args.out)
  config_dict = ppo_lib.config_to_dict(cfg)
  if is_main:
    with open(os.path.join(args.out, "config.json"), "w") as f:
      json.dump(config_dict, f, indent=2)

  try:
    env = envs.make(cfg.robot, cfg.env, residual=cfg.residual)
  except KeyError as e:
    raise SystemExit(f"error: {e.args[0]}") from None
  except ValueError as e:  # e.g. a robot or controller setting that the robot rejects
    raise SystemExit(f"error: {e}") from None
  try:
    ppo = ppo_lib.make_ppo(env, cfg, devices)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  initial_state = None
  metrics_path = os.path.join(args.out, "metrics.jsonl")
  if args.resume and checkpoint.steps(args.out):
    target = ppo.init(jax.random.PRNGKey(cfg.seed))
    try:
      initial_state, _, step = checkpoint.restore_intact(args.out, target)
    except checkpoint.CheckpointError as e:
      raise SystemExit(f"error: --resume: {e}") from None
    if is_main:
      _truncate_metrics(metrics_path, step)
      _prune_exports(args.out, set(checkpoint.steps(args.out)))
    print(f"resumed from {args.out}/checkpoints/{step} "
          f"(update {int(initial_state.update_steps)})", flush=True)
  elif args.resume:
    print(f"{args.out} holds no checkpoint yet: starting it from the beginning with its saved "
          "config", flush=True)
    if is_main:
      _truncate_metrics(metrics_path, 0)
      shutil.rmtree(os.path.join(args.out, "exports"), ignore_errors=True)

  from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
  writer = SummaryWriter(os.path.join(args.out, "tb")) if is_main else None
  metrics_file = open(metrics_path, "a") if is_main else None

  first_update = int(initial_state.update_steps) + 1 if initial_state is not None else 1

  def progress(step: int, metrics: Dict[str, float]) -> None:
    if not is_main:
      return
    if metrics.get("update") == first_update:
      print(f"first update after {time.perf_counter() - t_start:.1f} s (compiling "
            f"{metrics['time/compile_s']:.1f} s)", flush=True)
    print(_format(metrics), flush=True)
    # NaN (no episode finished yet) is written as null, keeping each line strict JSON.
    finite = {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
    metrics_file.write(json.dumps(finite) + "\n")
    metrics_file.flush()
    for k, v in finite.items():
      if v is not None:
        writer.add_scalar(k, v, step)

  def export(ts, directory: str) -> None:
    export_lib.export_policy(
        directory, ppo.networks, ts.params["policy"], ts.normalizer["state"],
        cfg.normalize_observations,
        extra_config={"robot": cfg.robot, **_robot_source(cfg.robot), "method": cfg.method,
                      "residual": cfg.residual,
                      "env_steps": int(ts.env_steps),
                      "env": export_lib.policy_settings(getattr(env, "unwrapped", env))})

  def save(ts) -> None:
    checkpoint.save(args.out, ts, config_dict, max_to_keep=cfg.keep_checkpoints or None)
    if is_main:  # the policy alone (a few MB), for evaluating the learning curve afterwards
      export(ts, os.path.join(args.out, "exports", str(int(ts.env_steps))))
      _prune_exports(args.out, set(checkpoint.steps(args.out)))

  if is_main:
    where = (f" on {len(devices)} devices ({jax.process_count()} process(es) x "
             f"{len(devices) // jax.process_count()}, {cfg.num_envs // len(devices)} envs each)"
             if len(devices) > 1 else "")
    print(f"training {cfg.robot} with {cfg.method}: {cfg.num_envs} envs x {cfg.unroll_length} "
          f"steps per update, to {cfg.num_timesteps:,} steps{where}", flush=True)
  try:
    result = trainer.train(env, cfg, initial_state=initial_state, progress_fn=progress,
                           checkpoint_fn=save, ppo=ppo)
  except trainer.NonFiniteLossError as e:
    last = checkpoint.steps(args.out)
    raise SystemExit(f"error: {e}; "
                     + (f"the newest checkpoint is {args.out}/checkpoints/{last[-1]}" if last
                        else "no checkpoint was written")) from None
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
