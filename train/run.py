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

On a terminal a progress bar with the remaining time follows the training (`--no-progress` turns
it off). The same run in-process, e.g. in a notebook: `train.train(robot=..., out=...,
progress_fn=...)` (`train.api`).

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
import sys
from typing import Any, Dict, List, Optional

from train import api
from train import envs
from train import parallel
from train import ppo as ppo_lib
from train import trainer
# The in-process API's pieces that scripts use through this module.
from train.api import DEFAULT_CACHE, RESUME_FIXED, compile_cache_dir, default_config  # pylint: disable=unused-import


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
  p.add_argument("--no-progress", action="store_true",
                 help="no progress bar (it shows only on a terminal anyway)")
  args = p.parse_args(argv)
  args.robot = envs.robot_name(args.robot)  # an MJCF path is recorded absolute
  if args.devices.strip().lower() != "all" and not args.devices.strip().isdigit():
    p.error(f"--devices expects 'all' or a positive integer, got {args.devices!r}")
  return args


def overrides_of(args: argparse.Namespace) -> Dict[str, Any]:
  """`--set KEY=VALUE` flags as a dict.

  Raises:
    SystemExit: a flag without "=".
  """
  out: Dict[str, Any] = {}
  for item in args.set:
    key, sep, value = item.partition("=")
    if not sep:
      raise SystemExit(f"error: --set expects KEY=VALUE, got {item!r}")
    out[key.strip()] = value
  return out


def enable_compile_cache(path: Optional[str]) -> None:
  """`api.enable_compile_cache`, with its error as a one-line exit."""
  try:
    api.enable_compile_cache(path)
  except api.TrainError as e:
    raise SystemExit(f"error: {e}") from None


def main(argv: Optional[List[str]] = None) -> int:
  args = parse_args(argv)
  enable_compile_cache(compile_cache_dir(args.compile_cache))
  if args.distributed:
    # Must precede any use of a device; coordinator and rank come from the environment.
    parallel.initialize_distributed()
  try:
    api.train(args.robot, args.method, out=args.out, num_envs=args.num_envs,
              num_timesteps=args.num_timesteps, seed=args.seed, beta=args.beta,
              overrides=overrides_of(args), resume=args.resume, overwrite=args.overwrite,
              devices=args.devices, compile_cache=args.compile_cache,
              progress_bar=False if args.no_progress else None)
  except (api.TrainError, trainer.NonFiniteLossError) as e:
    raise SystemExit(f"error: {e}") from None
  return 0


if __name__ == "__main__":
  sys.exit(main())
