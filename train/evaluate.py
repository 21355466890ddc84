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
import dataclasses
import json
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from train import env as env_lib

POLICIES = ("base", "oracle", "mbc")


def make_policy_step(env: env_lib.BipedEnv, policy: str, actor: Optional[Callable] = None):
  """(state, carry) -> (state, carry) for one control step of a scripted or learned policy."""
  if policy == "base":
    return lambda s, c: (env.step(s, jnp.zeros((env.action_size,))), c)
  if policy == "oracle":
    return lambda s, c: (env.step(s, s.info["oracle_torque"]), c)
  if policy == "mbc":
    return lambda s, c: (env.step_mbc(s), c)
  if policy == "learned":
    def step(s, c):
      c, a = actor(c, s.obs["state"])
      return env.step(s, a), c
    return step
  raise ValueError(f"unknown policy {policy!r}; choose from {POLICIES} or --checkpoint")


def evaluate(robot: str, policy: str = "base", beta: float = 1.0, episodes: int = 10,
             seed: int = 0, seconds: float = 5.0, actor=None, init_carry=None, residual=None,
             record_qpos: bool = False, env_overrides=None) -> dict:
  """Runs `episodes` batched episodes; returns the paper's metrics (and per-episode arrays)."""
  if residual is None:
    residual = policy != "oracle"
  env = env_lib.BipedEnv(robot, residual=residual, beta=beta, episode_seconds=seconds,
                         **(env_overrides or {}))
  n_steps = env.config.episode_length
  step = make_policy_step(env, policy, actor)
  carry0 = init_carry if init_carry is not None else jnp.zeros(())

  def run(key):
    state = env.reset(key)

    def body(c, _):
      s, carry, alive = c
      s, carry = step(s, carry)
      m = s.metrics
      out = (alive, m["dcm_error"], m["foot_error"], m["return_no_torque"], s.done,
             s.data.qpos if record_qpos else jnp.zeros(()))
      alive = alive * (1.0 - s.done)
      return (s, carry, alive), out

    _, (alive, dcm, foot, ret, done, qpos) = jax.lax.scan(
        body, (state, carry0, jnp.ones(())), None, length=n_steps)
    return alive, dcm, foot, ret, done, qpos

  keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
  t0 = time.perf_counter()
  alive, dcm, foot, ret, done, qpos = jax.device_get(jax.jit(jax.vmap(run))(keys))
  wall = time.perf_counter() - t0
  alive = np.asarray(alive)  # (E, T): 1 while the episode runs (the terminating step included)
  terminated = (np.asarray(done) * alive).sum(axis=1) > 0
  steps = alive.sum(axis=1)
  per_ep = lambda x: (np.asarray(x) * alive).sum(axis=1) / np.maximum(steps, 1)
  dcm_ep, foot_ep = 100 * per_ep(dcm), 100 * per_ep(foot)
  ret_ep = (np.asarray(ret) * alive).sum(axis=1)
  out = {
      "robot": robot, "policy": policy, "beta": beta, "episodes": episodes, "seed": seed,
      "seconds": seconds,
      "success_rate": float(100 * np.mean(~terminated)),
      "dcm_tracking_cm": [float(dcm_ep.mean()), float(dcm_ep.std())],
      "foot_tracking_cm": [float(foot_ep.mean()), float(foot_ep.std())],
      "return": float(ret_ep.mean()),
      "survived_s": [float(x) for x in steps * env.dt],
      "wall_time_s": round(wall, 2),
  }
  if record_qpos:
    out["_qpos"] = np.asarray(qpos)
    out["_env"] = env
  return out


def _video(path, env, qpos, alive_steps, fps=30):
  import mujoco
  from wbc_jax.walk import _frame, _renderer, _write_video
  r = _renderer(env.mj_model)
  d = mujoco.MjData(env.mj_model)
  every = max(1, int(round(1 / (fps * env.dt))))
  frames = []
  for q in qpos[:alive_steps:every]:
    d.qpos[:] = q
    mujoco.mj_forward(env.mj_model, d)
    frames.append(_frame(r, env.mj_model, d))
  _write_video(path, frames, fps)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default=None, help="default: the checkpoint's robot, else kangaroo")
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
  kw = {}
  if args.wbc:
    if args.checkpoint:
      print("error: --wbc applies to scripted policies; a checkpoint's base controller comes "
            "from its export", file=sys.stderr)
      return 2
    try:
      kw["env_overrides"] = {"wbc_overrides": env_lib.parse_wbc_overrides(args.wbc)}
    except ValueError as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
  policy = args.policy
  robot = args.robot
  trained_steps = None
  if args.checkpoint:
    import os
    from train import networks
    path = args.checkpoint
    if os.path.isdir(os.path.join(path, "export")):
      path = os.path.join(path, "export")
    try:
      actor, init_carry, exported = networks.load_exported(path)
    except (OSError, ValueError, KeyError) as e:
      print(f"error: cannot load an exported policy from {args.checkpoint}: {e}", file=sys.stderr)
      return 2
    exported_robot = exported.get("robot")
    if robot is not None and exported_robot and exported_robot != robot:
      print(f"error: the checkpoint was trained on {exported_robot!r}, not {robot!r}",
            file=sys.stderr)
      return 2
    robot = robot or exported_robot
    try:  # the base controller the policy was trained on (contact model, QP iterations)
      settings = env_lib.export_settings(exported)
    except ValueError as e:
      print(f"error: {args.checkpoint}: {e}", file=sys.stderr)
      return 2
    kw = dict(actor=actor, init_carry=init_carry(), residual=exported.get("residual", True),
              env_overrides=settings)
    policy = "learned"
    trained_steps = exported.get("env_steps")
  robot = robot or "kangaroo"
  try:
    out = evaluate(robot, policy, args.beta, args.episodes, args.seed, args.seconds,
                   record_qpos=bool(args.video), **kw)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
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
