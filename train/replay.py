"""Replay a policy in plain C MuJoCo, with the env's randomization, timing and delay.

    python -m train.replay --policy {DIR,F.onnx,base,oracle} --robot NAME --seconds S [--beta B] \
        [--episodes N] [--seed S] [--json] [--video out.mp4]

DIR is a `train.run` output directory (or its `export/`), as written by
`train.export.export_policy`, or an ONNX file of it (`python -m train.export DIR --onnx F.onnx`,
run with onnxruntime). Each episode is one `train.envs.biped.BipedEnv` episode, step for
step: the env's own control tick (`train.envs.tick`: keys, commands, noise, planner, base and
oracle WBC, rewards, termination, observation) runs jitted, and only the physics and the dynamics
are C MuJoCo's (`mujoco.mj_step` in place of `mjx.step`):

* physics at 1 kHz on the *true* model M′: a copy of the C `MjModel` carrying the sampled
  `ModelParams` (masses, inertias, joint friction and damping, floor friction);
* control at 200 Hz: α_t · clip(τ_b,t + τ_r,t) (residual) or α_t · clip(τ_t) (direct torque),
  held for the 5 substeps;
* the base torque τ_b,t+1 from the noisy state seen Δt_delay substeps before the tick, on the
  *nominal* model (`wbc_jax.dynamics.from_mujoco`, then the env's own jitted planner and WBC);
* the random streams of the env, through the same tick functions (`Tick.first_clock`,
  `next_clock`, `observe`) and `train.envs.randomize.sample_params`. Episode i of seed s uses
  key i of `jax.random.split(jax.random.PRNGKey(s), episodes)`, as `train.evaluate` does.

The C and MJX physics differ slightly, so trajectories drift apart; the statistics (success
rate, tracking) are what agree. One episode prints the walking CLI's JSON
(`wbc_jax.walking.summarize`); several print the evaluation's success rate and tracking.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import sys
import time
from typing import Any, Callable, List, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from train import envs
from train import export as export_lib
from train.envs import biped
from train.envs import randomize
from wbc_jax import dynamics
from wbc_jax import render
from wbc_jax import walking

SCRIPTED = ("base", "oracle")


class ReplayError(Exception):
  """A bad command line: unknown policy, unreadable export, mismatched robot or sizes."""


# ---------------------------------------------------------------------------------------------
# Policies.


@dataclasses.dataclass(frozen=True)
class Policy:
  """What acts on the replay.

  Attributes:
    name: "base", "oracle" or "learned".
    residual: the action is τ_r added to τ_b, else the full torque.
    policy_fn: for "learned", `(carry, obs (obs_size,)) -> (carry, action (nu,))`.
    init_carry: for "learned", `() -> carry` at each episode start.
    config: the export's config.json ({} for scripted policies).
  """

  name: str
  residual: bool
  policy_fn: Optional[Callable] = None
  init_carry: Optional[Callable] = None
  config: Any = dataclasses.field(default_factory=dict)


def load_policy(spec: str) -> Policy:
  """"base", "oracle", an export directory (a `train.run` DIR or its `export/`), or an ONNX file
  of `python -m train.export DIR --onnx` (a path ending in .onnx, run with onnxruntime).

  Raises:
    ReplayError: `spec` is no scripted policy and no readable export.
  """
  if spec in SCRIPTED:
    return Policy(spec, residual=spec != "oracle")
  if spec.endswith(".onnx"):
    if not os.path.isfile(spec):
      raise ReplayError(f"--policy {spec!r}: no such ONNX file")
    d, load = spec, export_lib.load_onnx
  else:
    if not os.path.isdir(spec):
      raise ReplayError(f"--policy {spec!r} is neither one of {SCRIPTED} nor a directory "
                        "nor an .onnx file")
    try:
      d = export_lib.find_export(spec)
    except FileNotFoundError as e:
      raise ReplayError(f"--policy: {e}") from None
    load = export_lib.load_exported
  try:
    exported = load(d)
    carry = exported.init_carry()
    n = int(exported.config["observation_size"])
    nu = int(exported.config["action_size"])
    _, action = exported.policy_fn(carry, jnp.zeros((n,)))  # checks the params fit the network
    if tuple(action.shape) != (nu,):
      raise ValueError(f"the network gives actions of shape {tuple(action.shape)}, not ({nu},)")
  except Exception as e:  # corrupt msgpack/JSON, missing keys, params that don't fit: one message
    raise ReplayError(f"--policy {spec!r}: cannot load the exported policy in {d}: "
                      f"{type(e).__name__}: {e}") from None
  return Policy("learned", bool(exported.config.get("residual", True)), exported.policy_fn,
                exported.init_carry, exported.config)


# ---------------------------------------------------------------------------------------------
# The episode.


@dataclasses.dataclass
class Episode:
  """The host-side state of one replayed episode (mutable; `Replay.step` advances it).

  Attributes:
    model: the true, randomized C model M′.
    data: its data.
    info: the env's per-step info that the replay needs (jax arrays, as in `BipedEnv`).
    obs: the actor observation obs["state"] at the current tick, (obs_size,).
    carry: the learned policy's recurrent state (None for scripted policies).
    steps: control steps taken.
    done: the episode terminated (‖e_ξ‖ > 0.2 m, a fall, or a non-finite / reset C state).
    reason: why it terminated ("dcm", "fall", "nonfinite") or None.
  """

  model: mujoco.MjModel
  data: mujoco.MjData
  info: dict
  obs: jax.Array
  carry: Any = None
  steps: int = 0
  done: bool = False
  reason: Optional[str] = None


def policy_env_config(policy: Policy, beta: float, seconds: float, **fields) -> biped.EnvConfig:
  """The `EnvConfig` a policy runs in: for an export, the base controller it was trained on
  (`train.export.export_settings`), then `fields`.

  Raises:
    ReplayError: the export's recorded env settings are malformed.
  """
  settings = {}
  if policy.name == "learned":
    try:
      settings = export_lib.export_settings(policy.config)
    except ValueError as e:
      raise ReplayError(f"the exported policy: {e}") from None
  return biped.EnvConfig(**{**settings, **fields, "beta": float(beta),
                            "episode_seconds": float(seconds)})


def c_physics(m: mujoco.MjModel, d: mujoco.MjData, n_before: int):
  """`SUBSTEPS` C MuJoCo steps holding `d.ctrl`, in place: (q_obs, v_obs, finite), the state
  after substep `n_before` (the base policy's observation) and whether the state stayed sound
  (C MuJoCo resets a diverging state to qpos0 with a warning, where MJX gives NaNs)."""
  bad_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
  q_obs, v_obs = d.qpos.copy(), d.qvel.copy()
  for i in range(biped.SUBSTEPS):
    mujoco.mj_step(m, d)
    if i + 1 == n_before:
      q_obs, v_obs = d.qpos.copy(), d.qvel.copy()
  finite = (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == bad_before
            and np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)))
  return q_obs, v_obs, np.bool_(finite)


class Replay:
  """`BipedEnv` episodes in C MuJoCo, for a scripted or exported policy.

  The env's own control tick (`BipedEnv.tick`, `train.envs.tick`) runs every step, jitted; only
  the physics (`physics`, by default `c_physics`) and the dynamics (`wbc_jax.dynamics.
  from_mujoco`) are C MuJoCo's.

  Args:
    robot: a robot of `robots.names()` or an MJCF biped's path.
    policy: a `Policy` (see `load_policy`).
    config: the env's `EnvConfig` (e.g. `policy_env_config(policy, beta, seconds)`).
    physics: `(model, data, n_before) -> (q_obs, v_obs, finite)`, stepping `data` in place.
  """

  def __init__(self, robot: str, policy: Policy, config: biped.EnvConfig = biped.EnvConfig(),
               physics: Callable = c_physics):
    self.policy = policy
    self.env = env = biped.BipedEnv(robot, config, residual=policy.residual)
    self._check_sizes(policy)
    self.physics = physics
    self.nominal = env.mj_model
    self._nominal_data = mujoco.MjData(self.nominal)
    self._spec = env.walker.spec
    self._n_steps = env.config.episode_length
    tick = env.tick
    with_oracle = policy.name == "oracle"

    def first(key):
      k_model, clock = tick.first_clock(key)
      params = (randomize.sample_params(env.mjx_model, k_model, env.randomization)
                if env.config.randomize_model else randomize.nominal_params(env.mjx_model))
      qvel = jnp.zeros((env.mjx_model.nv,), env.home_qpos.dtype)
      return params, clock, tick.observe(clock.k_noise, env.home_qpos, qvel)

    def begin(info, action):
      tau = tick.torque(action, info["base_torque"], policy.residual)
      return tau, info["alpha"] * tau, tick.next_clock(info)

    def finish(clock, planner, dyn_true, dyn_base, mu, qpos, qvel, qpos_n, qvel_n, tau,
               tau_prev, oracle_prev, finite):
      with jax.default_matmul_precision("highest"):
        return tick(clock, planner, dyn_true, dyn_base, mu, qpos, qvel, qpos_n, qvel_n, tau,
                    tau_prev, oracle_prev, finite, with_oracle=with_oracle)

    self._first = jax.jit(first)
    self._begin = jax.jit(begin)
    self._observe = jax.jit(tick.observe)
    self._init_planner = jax.jit(env.walker.init)
    self._tick = jax.jit(finish)

  @property
  def episode_length(self) -> int:
    return self._n_steps

  def _check_sizes(self, policy: Policy):
    if policy.name != "learned":
      return
    env = self.env
    n, nu = int(policy.config["observation_size"]), int(policy.config["action_size"])
    if (n,) != env.observation_size["state"] or nu != env.action_size:
      raise ReplayError(
          f"the exported policy takes {n} observations and gives {nu} torques; "
          f"{env.robot_name}'s env has {env.observation_size['state'][0]} and {env.action_size}")

  def with_policy(self, policy: Policy) -> "Replay":
    """The same env and compiled pieces, acted on by another policy of the same kind.

    Raises:
      ReplayError: `policy` differs in residual mode or in needing the oracle.
    """
    if policy.residual != self.policy.residual or (policy.name == "oracle") != (
        self.policy.name == "oracle"):
      raise ReplayError(f"cannot swap the {self.policy.name} policy for {policy.name}: build a "
                        "new Replay")
    self._check_sizes(policy)
    other = copy.copy(self)
    other.policy = policy
    other._nominal_data = mujoco.MjData(self.nominal)
    return other

  # Host side -------------------------------------------------------------------------------
  def true_model(self, params: randomize.ModelParams) -> mujoco.MjModel:
    """A copy of the nominal C model with the sampled fields of `params` (as `apply_params`).

    Like `apply_params` on MJX, only the fields change: constants derived from them at compile
    time (`mj_setConst`: invweights, subtree masses) stay nominal, as they do in the env.
    """
    m = copy.deepcopy(self.nominal)
    p = jax.device_get(params)
    m.body_mass[:] = p.body_mass
    m.body_inertia[:] = p.body_inertia
    m.dof_frictionloss[:] = p.dof_frictionloss
    m.dof_damping[:] = p.dof_damping
    m.pair_friction[:] = p.pair_friction
    return m

  def _dynamics(self, m, d) -> dynamics.Dynamics:
    dynamics.forward_mujoco(m, d)
    return dynamics.from_mujoco(m, d, self._spec)

  def _base_dynamics(self, qpos_n, qvel_n) -> dynamics.Dynamics:
    """The base policy's belief: the nominal model at the noisy state."""
    d = self._nominal_data
    d.qpos[:], d.qvel[:] = np.asarray(qpos_n), np.asarray(qvel_n)
    return self._dynamics(self.nominal, d)

  def reset(self, key: jax.Array) -> Episode:
    """`BipedEnv.reset(key)` in C MuJoCo: the true model, the home state and the first tick."""
    env = self.env
    params, clock, (qpos_n, qvel_n) = self._first(key)
    m = self.true_model(params)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.home_qpos, np.float64)  # the env's float32 home posture
    dyn_true = self._dynamics(m, d)
    planner = self._init_planner(dyn_true, 0.0)
    dyn_base = self._base_dynamics(qpos_n, qvel_n)
    zeros = jnp.zeros((env.action_size,), jnp.float32)
    mu = params.pair_friction[:, 0]
    out = self._tick(clock, planner, dyn_true, dyn_base, mu, d.qpos, d.qvel, qpos_n, qvel_n,
                     zeros, zeros, zeros, np.bool_(True))
    ep = Episode(model=m, data=d, info={"mu": mu, **out.info(clock, zeros)}, obs=out.obs["state"])
    if self.policy.name == "learned":
      ep.carry = self.policy.init_carry()
    return ep

  def action(self, ep: Episode) -> np.ndarray:
    """The policy's action at the current tick: τ_r (residual) or τ (direct), (nu,) N·m."""
    if self.policy.name == "base":
      return np.zeros((self.env.action_size,), np.float32)
    if self.policy.name == "oracle":
      return np.asarray(ep.info["oracle_torque"])
    ep.carry, a = self.policy.policy_fn(ep.carry, ep.obs)
    return np.asarray(a)

  def step(self, ep: Episode, action: Optional[np.ndarray] = None) -> dict:
    """One control step of Algorithm 1 (`BipedEnv.step`) in C MuJoCo; advances `ep`.

    Args:
      ep: the episode (from `reset`), not done.
      action: τ_r or τ (nu,); by default the policy's.

    Returns:
      This step's row: time (s), dcm_error (m), foot_error (2,) m, base_pos (3,), base_yaw,
      command (3,) (the planner's, clipped), fallback (the QP behind the applied torque),
      saturation (share of joints at their limit), return_no_torque, terminated.
    """
    info = ep.info
    a = self.action(ep) if action is None else np.asarray(action, np.float32)
    tau, ctrl, clock = self._begin({k: v for k, v in info.items() if k != "mu"}, jnp.asarray(a))
    m, d = ep.model, ep.data
    d.ctrl[:] = np.asarray(ctrl)  # float32, as in the env
    q_obs, v_obs, finite = self.physics(m, d, biped.SUBSTEPS - int(info["delay"]))
    qpos_n, qvel_n = self._observe(clock.k_noise, q_obs, v_obs)
    dyn_true = self._dynamics(m, d)
    dyn_base = self._base_dynamics(qpos_n, qvel_n)
    fallback = info["fallback_oracle" if self.policy.name == "oracle" else "fallback_base"]
    out = self._tick(clock, info["planner"], dyn_true, dyn_base, info["mu"], d.qpos, d.qvel,
                     qpos_n, qvel_n, tau, info["last_torque"], info["oracle_torque"], finite)
    tau_np = np.asarray(tau)
    row = {
        "time": float(clock.t), "dcm_error": float(out.metrics["dcm_error"]),
        "foot_error": np.asarray(out.foot_error), "base_pos": d.qpos[:3].copy(),
        "base_yaw": float(walking.yaw_of_quat(d.qpos[3:7])),
        "command": np.asarray(out.planner.command), "fallback": bool(fallback),
        "saturation": float(np.mean(np.abs(tau_np) >= 0.999 * np.asarray(self.env.action_scale))),
        "return_no_torque": float(out.metrics["return_no_torque"]),
        "terminated": bool(out.terminated),
    }
    ep.info = {"mu": info["mu"], **out.info(clock, tau)}
    ep.obs = out.obs["state"]
    ep.steps += 1
    if row["terminated"]:
      ep.done = True
      ep.reason = ("nonfinite" if not finite else
                   "fall" if d.qpos[2] < self.env.tick.fall_height else "dcm")
    return row

  def run(self, key: jax.Array, max_steps: Optional[int] = None, frames: Optional[list] = None,
          fps: int = 30) -> tuple[List[dict], Episode]:
    """One episode of `episode_length` steps (or `max_steps`), stopped at its termination.

    Returns:
      (rows, final Episode); with `frames`, appends rendered frames to it.
    """
    ep = self.reset(key)
    rows = []
    renderer = render.renderer(self.nominal) if frames is not None else None
    every = max(1, int(round(1 / (fps * biped.CTRL_DT))))
    for k in range(self._n_steps if max_steps is None else max_steps):
      rows.append(self.step(ep))
      if renderer is not None and k % every == 0:
        frames.append(render.frame(renderer, ep.model, ep.data))
      if ep.done:
        break
    return rows, ep


def to_log(rows: List[dict]) -> walking.Log:
  """Rows of `Replay.step` as the walking CLI's `Log`."""
  col = lambda k: np.asarray([r[k] for r in rows])
  return walking.Log(time=col("time"), dcm_error=col("dcm_error"), foot_error=col("foot_error"),
               base_pos=col("base_pos"), base_yaw=col("base_yaw"), command=col("command"),
               fallback=col("fallback"), saturation=col("saturation"))


def replay(robot: str, policy: str = "base", beta: float = 1.0, seconds: float = 5.0,
           episodes: int = 1, seed: int = 0, video: Optional[str] = None, **env_fields) -> dict:
  """Replays `episodes` episodes of seed `seed`, as `train.evaluate` draws them.

  Returns:
    With one episode, the walking CLI's JSON (`wbc_jax.walking.summarize`) plus the termination
    reason; with several, the evaluation's metrics (success rate, DCM and foot tracking in cm as
    mean ± std over episodes of each episode's mean, return without R_τ).

  Raises:
    ReplayError: bad policy, robot/policy mismatch, fewer than one episode, or no way to write
      the video.
  """
  if not episodes >= 1:
    raise ReplayError(f"episodes must be at least 1, got {episodes}")
  if video:
    try:
      render.check_video_writer()
    except RuntimeError as e:
      raise ReplayError(f"--video: {e}") from None
  pol = load_policy(policy)
  exported_robot = pol.config.get("robot")
  if exported_robot and exported_robot != robot:
    raise ReplayError(f"the exported policy was trained on {exported_robot!r}, not {robot!r}")
  config = policy_env_config(pol, beta, seconds, **env_fields)
  rep = Replay(robot, pol, config)  # unknown robot: ValueError
  keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
  t0 = time.perf_counter()
  logs = []
  frames = [] if video else None
  for i in range(episodes):
    try:
      rows, ep = rep.run(keys[i], frames=frames if i == 0 else None)
    except RuntimeError as e:  # no offscreen GL for the video
      raise ReplayError(str(e)) from None
    logs.append((rows, ep))
  wall = time.perf_counter() - t0
  name = policy if pol.name != "learned" else "learned"
  if episodes == 1:
    rows, ep = logs[0]
    out = walking.summarize(to_log(rows), ep.done, ep.steps * rep.env.dt, seconds)
    out.update(termination=ep.reason, return_no_torque=round(sum(r["return_no_torque"]
                                                                 for r in rows), 3))
  else:
    dcm = np.array([100 * np.mean([r["dcm_error"] for r in rows]) for rows, _ in logs])
    foot = np.array([100 * np.mean([np.mean(r["foot_error"]) for r in rows]) for rows, _ in logs])
    ret = np.array([sum(r["return_no_torque"] for r in rows) for rows, _ in logs])
    out = {
        "success_rate": float(100 * np.mean([not ep.done for _, ep in logs])),
        "dcm_tracking_cm": [float(dcm.mean()), float(dcm.std())],
        "foot_tracking_cm": [float(foot.mean()), float(foot.std())],
        "return": float(ret.mean()),
        "survived_s": [round(ep.steps * rep.env.dt, 3) for _, ep in logs],
        "terminations": [ep.reason for _, ep in logs],
    }
  out.update(robot=robot, policy=name, backend="mujoco", beta=beta, episodes=episodes, seed=seed,
             seconds=seconds, wall_time_s=round(wall, 2))
  if video:
    render.write_video(video, frames)
    out["video"] = video
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m train.replay", description=__doc__.split("\n")[0])
  ap.add_argument("--policy", required=True,
                  help="base, oracle, or an exported policy (a train.run DIR, its export/, or "
                  "an .onnx file of it)")
  ap.add_argument("--robot", default=None, help="a robot's name or an MJCF biped's path (.xml); "
                  "default: the export's robot, else kangaroo")
  ap.add_argument("--seconds", type=float, default=5.0)
  ap.add_argument("--beta", type=float, default=1.0)
  ap.add_argument("--episodes", type=int, default=1)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--json", action="store_true", help="one line of JSON")
  ap.add_argument("--video", help="mp4 of the first episode (needs mediapy or imageio, and GL)")
  args = ap.parse_args(argv)
  try:  # the flags first, before any policy is loaded or anything compiles
    if args.episodes < 1:
      raise ReplayError(f"--episodes must be at least 1, got {args.episodes}")
    if not (math.isfinite(args.seconds) and args.seconds >= biped.CTRL_DT):
      raise ReplayError(f"--seconds must be a finite number >= {biped.CTRL_DT:g} (one control "
                        f"period), got {args.seconds}")
    biped.EnvConfig(beta=args.beta)  # β within its range
    if args.video:
      try:
        render.check_video_writer()
      except RuntimeError as e:
        raise ReplayError(f"--video: {e}") from None
    robot = envs.robot_name(args.robot) if args.robot else None  # an MJCF path, absolute
    if robot is None:
      robot = (load_policy(args.policy).config.get("robot")
               if args.policy not in SCRIPTED else None) or "kangaroo"
    out = replay(robot, args.policy, args.beta, args.seconds, args.episodes, args.seed,
                 args.video)
  except (ReplayError, ValueError) as e:
    raise SystemExit(f"error: {e}") from None
  if args.json or args.episodes == 1:
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
  else:
    print(f"{out['robot']} {out['policy']} beta={out['beta']} (C MuJoCo): success "
          f"{out['success_rate']:.0f}%, DCM {out['dcm_tracking_cm'][0]:.2f}±"
          f"{out['dcm_tracking_cm'][1]:.2f} cm, foot {out['foot_tracking_cm'][0]:.2f}±"
          f"{out['foot_tracking_cm'][1]:.2f} cm, return {out['return']:.0f} "
          f"({out['episodes']} episodes, {out['wall_time_s']} s)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
