"""Evaluate a policy with the paper's protocol.

    python -m train.evaluate --robot kangaroo --policy {base,oracle,mbc} --beta 1.0 \
        --episodes 10 --seed 0 [--json] [--video out.mp4] [--wbc k_xi=2]
    python -m train.evaluate --checkpoint DIR ...        # a trained residual / direct policy

Each episode is 5 s of walking under the randomization of Table I at level β, with a random
command changed every 2 s. All episodes run batched on MJX (the CPU for a few, a GPU for the
paper's tables). Reported, as in the paper: success rate (no early termination within 5 s), DCM
tracking (cm, mean ± std over episodes of each episode's mean error), foot tracking (cm) and
return (the reward of Table III without R_τ, summed over the episode).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import sys
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from train import envs
from train import evaluator as evaluator_lib
from train import export as export_lib
from train import networks as networks_lib
from train.envs import biped
from train.envs import mbc as mbc_lib

POLICIES = ("base", "oracle", "mbc")


def scripted_policy(name: str, env) -> evaluator_lib.Policy:
  """Base (zero residual), Oracle (τ*, on a direct-torque env) or MBC (its env ignores the
  action), each as a program of its own (`evaluate` runs Base and Oracle through
  `program` instead)."""
  zeros = jnp.zeros((env.action_size,))
  if name in ("base", "mbc"):
    return evaluator_lib.Policy(lambda: (), lambda params, c, s: (c, zeros))
  if name == "oracle":
    return evaluator_lib.Policy(lambda: (), lambda params, c, s: (c, s.info["oracle_torque"]))
  raise ValueError(f"unknown policy {name!r}; choose from {POLICIES} or --checkpoint")


def exported_policy(exported: export_lib.ExportedPolicy) -> evaluator_lib.Policy:
  """An export's policy with its parameters baked into the program (an ONNX one included)."""
  return evaluator_lib.Policy(exported.init_carry,
                              lambda params, c, s: exported.policy_fn(c, s.obs["state"]))


# The compiled evaluations that `program` holds, the most recently used last: a few, so that
# evaluations that alternate between envs (the residual env and MBC's, a flat and a rough floor, as
# `train.reproduce` runs them) compile each env once, without keeping every env ever evaluated.
_PROGRAM: "collections.OrderedDict[Any, Any]" = collections.OrderedDict()
MAX_PROGRAMS = 3


def program(robot: str, config: biped.EnvConfig, network_config=None, episodes: int = 10,
            record_qpos: bool = False, mbc: bool = False):
  """(env, networks, jitted evaluation `(params, key, beta) -> Episodes`) of one env.

  The residual env with `evaluator.mixed_policy` (`network_config`'s actor): Base, Oracle and
  every learned policy of that network share this program, their weights and actor parameters
  being its `params` (`evaluator.MIX_WEIGHTS`). With `mbc`, MBC's env (`networks` is None).
  β is an argument too (`BipedEnv.reset`), so a β sweep compiles once; `config.beta` is not
  part of the program. The last `MAX_PROGRAMS` programs used are kept: a sequence of evaluations
  on one env (Oracle, Base, then a trained policy, at every β) compiles once, and so does each env
  of evaluations that alternate between envs.
  """
  config = dataclasses.replace(config, beta=1.0)  # β comes in as an argument
  network_config = actor_mean_config(network_config)
  key = (robot, config, network_config, int(episodes), bool(record_qpos), bool(mbc))
  if key in _PROGRAM:
    _PROGRAM.move_to_end(key)
  else:
    while len(_PROGRAM) >= MAX_PROGRAMS:
      _PROGRAM.popitem(last=False)
    if mbc:
      env, networks = make_env(robot, "mbc", config), None
      policy = scripted_policy("mbc", env)
    else:
      env = make_env(robot, "learned", config, residual=True)
      networks = networks_lib.make_networks(network_config, env.observation_size,
                                            env.action_size, env.action_scale)
      policy = evaluator_lib.mixed_policy(networks)
    run = evaluator_lib.make_evaluator(env, policy, episodes, config.episode_length, record_qpos)
    _PROGRAM[key] = (env, networks, run)
  return _PROGRAM[key]


def actor_mean_config(network_config):
  """`network_config` with the fields that the actor's mean action does not depend on (the
  critic's layers, the log std's initial value and range) at their defaults: the evaluation of
  the mean is one program for all of them (None stays None)."""
  if network_config is None:
    return None
  default = networks_lib.NetworkConfig()
  return dataclasses.replace(network_config, **{
      k: getattr(default, k)
      for k in ("value_hidden_sizes", "init_log_std", "min_log_std", "max_log_std")})


def held_network_config(robot: str, config: biped.EnvConfig, episodes: int,
                        record_qpos: bool = False):
  """The network of the held mixed-policy `program` of this env, if any, else the default one:
  the network that a scripted policy (whose actor weight is 0) evaluates with, so that it shares
  the program of the trained policies evaluated beside it."""
  config = dataclasses.replace(config, beta=1.0)
  for (r, c, net, n, rec, mbc) in reversed(_PROGRAM):  # the most recently used first
    if (r, c, n, rec, mbc) == (robot, config, int(episodes), bool(record_qpos), False):
      return net
  return networks_lib.NetworkConfig()


def placeholder_actor(env, networks) -> Any:
  """Actor parameters and a normalizer for a policy whose actor weight is 0 (Base, Oracle)."""
  return (networks_lib.init_params(networks, jax.random.PRNGKey(0))["policy"],
          {"state": networks_lib.init_statistics(env.observation_size["state"][0])})


def exported_actor(directory: str):
  """An export's actor with its parameters kept out of the program.

  `exported_policy` bakes an export's parameters into the compiled evaluation; here they are the
  evaluator's `params` argument instead, so that one compiled evaluation (`make_evaluator` with
  `evaluator.actor_policy(networks)`) serves every export of the same network on the same env.

  Args:
    directory: an export folder (`export.find_export`).

  Returns:
    (networks, params, config): `networks.make_networks` of the export's network (its critic is
    unused), `(actor params, {"state": normalizer})` as `evaluator.actor_policy` takes them, and
    the export's config.json.
  """
  exported = export_lib.load_exported(directory)
  config = exported.config
  n = int(config["observation_size"])
  networks = networks_lib.make_networks(exported.network_config,
                                        {"state": (n,), "privileged_state": (n,)},
                                        int(config["action_size"]), config["action_scale"])
  return networks, exported.params, config


def make_env(robot: str, policy: str, config: biped.EnvConfig, residual: Optional[bool] = None):
  """The env a policy is evaluated in: direct torque for the oracle, MBC's wrapper for MBC."""
  if residual is None:
    residual = policy != "oracle"
  env = biped.BipedEnv(robot, config, residual=residual)
  return mbc_lib.MBC(env) if policy == "mbc" else env


def evaluate(robot: str, policy: str = "base", beta: float = 1.0, episodes: int = 10,
             seed: int = 0, seconds: float = 5.0, exported=None, residual=None,
             record_qpos: bool = False, env_config: Optional[biped.EnvConfig] = None) -> dict:
  """Runs `episodes` batched episodes; returns the paper's metrics (and per-episode arrays).

  Args:
    robot, policy: the env and "base", "oracle", "mbc" or "learned" (with `exported`).
    beta, seconds: set on `env_config` (default `EnvConfig()`).
    exported: an `export.ExportedPolicy` for "learned".
    residual: the learned policy's action is residual (default: all but the oracle's).
    record_qpos: also return the true qpos of every step ("_qpos") and the env ("_env").

  Raises:
    ValueError: fewer than one episode, or a β or episode length that `EnvConfig` rejects.
  """
  if not episodes >= 1:
    raise ValueError(f"episodes must be at least 1, got {episodes}")
  if policy not in POLICIES + ("learned",):
    raise ValueError(f"unknown policy {policy!r}; choose from {POLICIES} or 'learned'")
  if policy == "learned" and exported is None:
    raise ValueError("the learned policy needs `exported` (export.load_exported)")
  config = dataclasses.replace(env_config or biped.EnvConfig(), beta=float(beta),
                               episode_seconds=float(seconds))
  key = jax.random.PRNGKey(seed)
  if policy == "learned" and exported.params is None:
    # A policy whose parameters are not JAX arrays (an ONNX file): a program of its own.
    env = make_env(robot, policy, config, residual)
    run = evaluator_lib.make_evaluator(env, exported_policy(exported), episodes,
                                       config.episode_length, record_qpos)
    args = ((), key)
  elif policy == "mbc":
    env, _, run = program(robot, config, None, episodes, record_qpos, mbc=True)
    args = ((), key, jnp.float32(config.beta))
  else:
    if policy == "learned":
      net_cfg, actor_params = exported.network_config, exported.params
      if residual is None:
        residual = exported.config.get("residual", True)
      weights = evaluator_lib.MIX_WEIGHTS["residual" if residual else "direct"]
    else:
      net_cfg = held_network_config(robot, config, episodes, record_qpos)
      weights = evaluator_lib.MIX_WEIGHTS[policy]
    env, networks, run = program(robot, config, net_cfg, episodes, record_qpos)
    if policy == "learned":
      size = exported.config.get("observation_size")
      if size is not None and int(size) != env.observation_size["state"][0]:
        raise ValueError(f"the exported policy observes {size} values; {robot}'s env gives "
                         f"{env.observation_size['state'][0]}")
    else:
      actor_params = placeholder_actor(env, networks)
    args = ((jnp.asarray(weights, jnp.float32), actor_params), key, jnp.float32(config.beta))
  t0 = time.perf_counter()
  ep = jax.device_get(run(*args))
  wall = time.perf_counter() - t0
  out = {"robot": robot, "policy": policy, "beta": beta, "episodes": episodes, "seed": seed,
         "seconds": seconds, **evaluator_lib.paper_metrics(ep, env.dt),
         "wall_time_s": round(wall, 2)}
  if record_qpos:
    out["_qpos"] = np.asarray(ep.qpos)
    out["_env"] = env
  return out


def _video(path, env, qpos, alive_steps, fps=30):
  import mujoco  # pylint: disable=g-import-not-at-top
  from wbc_jax import render  # pylint: disable=g-import-not-at-top
  r = render.renderer(env.mj_model)
  d = mujoco.MjData(env.mj_model)
  every = max(1, int(round(1 / (fps * env.dt))))
  frames = []
  for q in qpos[:alive_steps:every]:
    d.qpos[:] = q
    mujoco.mj_forward(env.mj_model, d)
    frames.append(render.frame(r, env.mj_model, d))
  render.write_video(path, frames, fps)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default=None, help="a robot's name or an MJCF biped's path (.xml); "
                  "default: the checkpoint's robot, else kangaroo")
  ap.add_argument("--policy", default="base", choices=POLICIES)
  ap.add_argument("--checkpoint", help="a train.run output DIR (its export/) to evaluate instead")
  ap.add_argument("--beta", type=float, default=1.0)
  ap.add_argument("--episodes", type=int, default=10)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--seconds", type=float, default=5.0)
  ap.add_argument("--json", action="store_true")
  ap.add_argument("--video", help="mp4 of the first episode")
  ap.add_argument("--wbc", default="", metavar="NAME=VALUE[,...]",
                  help="WBC gain overrides for a scripted policy (EnvConfig.wbc_overrides), "
                       "e.g. k_xi=2")
  args = ap.parse_args(argv)
  # The flags first, before any policy is loaded or anything compiles.
  if args.episodes < 1:
    raise SystemExit(f"error: --episodes must be at least 1, got {args.episodes}")
  if not (math.isfinite(args.seconds) and args.seconds >= biped.CTRL_DT):
    raise SystemExit(f"error: --seconds must be a finite number >= {biped.CTRL_DT:g} (one "
                     f"control period), got {args.seconds}")
  try:
    biped.EnvConfig(beta=args.beta)  # β within its range
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  if args.video:
    from wbc_jax import render  # pylint: disable=g-import-not-at-top
    try:
      render.check_video_writer()
    except RuntimeError as e:
      raise SystemExit(f"error: --video: {e}") from None
  kw = {}
  if args.wbc:
    if args.checkpoint:
      raise SystemExit("error: --wbc applies to scripted policies; a checkpoint's base "
                       "controller comes from its export")
    try:
      kw["env_config"] = biped.EnvConfig(wbc_overrides=biped.parse_wbc_overrides(args.wbc))
    except ValueError as e:
      raise SystemExit(f"error: {e}") from None
  policy = args.policy
  robot = envs.robot_name(args.robot) if args.robot else None  # an MJCF path, absolute
  trained_steps = None
  if args.checkpoint:
    try:
      loaded = export_lib.load_exported(export_lib.find_export(args.checkpoint))
      exported = loaded.config
    except FileNotFoundError as e:
      raise SystemExit(f"error: --checkpoint: {e}") from None
    except (OSError, ValueError, KeyError) as e:
      raise SystemExit(f"error: cannot load an exported policy from {args.checkpoint}: "
                       f"{type(e).__name__}: {e}") from None
    exported_robot = exported.get("robot")
    if robot is not None and exported_robot and exported_robot != robot:
      raise SystemExit(f"error: the checkpoint was trained on {exported_robot!r}, not {robot!r}")
    robot = robot or exported_robot
    try:  # the base controller the policy was trained on (contact model, QP iterations)
      settings = biped.EnvConfig(**export_lib.export_settings(exported))
    except ValueError as e:
      raise SystemExit(f"error: {args.checkpoint}: {e}") from None
    kw = dict(exported=loaded, residual=exported.get("residual", True), env_config=settings)
    policy = "learned"
    trained_steps = exported.get("env_steps")
  robot = robot or "kangaroo"
  try:
    out = evaluate(robot, policy, args.beta, args.episodes, args.seed, args.seconds,
                   record_qpos=bool(args.video), **kw)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  if args.video:
    _video(args.video, out.pop("_env"), out.pop("_qpos")[0], int(out["survived_s"][0] / 0.005))
    out["video"] = args.video
  out.pop("_qpos", None)
  out.pop("_env", None)
  if trained_steps is not None:  # where on the learning curve this policy is
    out["env_steps"] = int(trained_steps)
  if args.json:
    print(json.dumps(out))
  else:
    print(f"{out['robot']} {out['policy']} beta={out['beta']}: success {out['success_rate']:.0f}%, "
          f"DCM {out['dcm_tracking_cm'][0]:.2f}±{out['dcm_tracking_cm'][1]:.2f} cm, "
          f"foot {out['foot_tracking_cm'][0]:.2f}±{out['foot_tracking_cm'][1]:.2f} cm, "
          f"return {out['return']:.0f} ({out['episodes']} episodes, {out['wall_time_s']} s)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
