"""The randomized, delayed biped env of the paper's Algorithm 1, on MJX.

For every env (single-env API, `jax.vmap`ped by the training wrappers), each control step
(200 Hz, 5 physics substeps at 1 kHz) does:

1. applies τ_t = clip(τ_b,t + τ_r,t) (residual) or clip(τ_r,t) (direct torque) through the
   motors as α_t · τ_t, for all 5 substeps;
2. after 5 − Δt_delay substeps, takes the noisy state s′ (Table I noise) that the base policy will
   act on: the base torque τ_b,t+1 = π_b(M, s′) is computed on the *nominal* model M from that
   stale, noisy state;
3. finishes the substeps, samples α_t+1 and Δt_delay for the next step, and computes the oracle
   torque τ*_t+1 = π_*(M′, s_t+1) / α_t+1 from the true state on the true, randomized model M′;
4. scores the step with the rewards of Table III and terminates on ‖e_ξ‖ > 0.2 m, a fall or a
   non-finite state.

Base and oracle share the planner (time-driven, replanning on the true foot touchdowns); both run
the same `wbc_jax` controller, on different `Dynamics`. Commands are resampled every 2 s.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

import robots
from train import envs
from train import randomize as R
from train.wrappers import State
from wbc_jax import controller as C
from wbc_jax import dynamics as D
from wbc_jax import walk as W

SUBSTEPS = W.SUBSTEPS
SIM_DT = W.SIM_DT
CTRL_DT = W.SIM_DT * W.SUBSTEPS


@dataclasses.dataclass(frozen=True)
class RewardConfig:
  """Table III: each term is w · exp(−λ d)."""

  dcm: tuple = (20.0, 10.0)  # d = ‖e_ξ‖ (m)
  foot: tuple = (5.0, 10.0)  # d = ‖e_foot‖ (m), both feet
  torso_rot: tuple = (1.0, 10.0)  # d = ‖e_rot‖ (rad)
  torque: tuple = (5.0, 0.01)  # d = ‖τ − τ*‖ (Nm)
  smooth: tuple = (0.01, 0.01)  # d = ‖τ_t − τ_t−1‖ (Nm)
  termination: float = -20.0
  use_torque_reward: bool = True


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Everything the env reads (hashable; saved beside checkpoints)."""

  beta: float = 1.0
  episode_seconds: float = 10.0  # 10 s in training, 5 s in the paper's evaluation
  command_period: float = 2.0  # s between command draws
  command_fraction: tuple = (0.75, 0.5, 0.5)  # of the robot's max |vx|, |vy|, |wz|
  dcm_termination: float = 0.2  # m
  fall_height: float = 0.6  # share of the home base height
  terrain_roughness: float = 0.0  # m std of a heightfield; 0 = flat plane (the paper's table)
  randomize_model: bool = True
  qp_solver: str = "auto"  # the WBC's QP solver for base and oracle (`wbc_jax.qp.SOLVERS`)
  qp_iterations: Optional[int] = None  # interior-point iterations; None: the WBC's default
  # (`wbc_jax.controller.default_iterations`)
  contact_model: Optional[str] = None  # the WBC's "points" or "wrench"; None: its default
  mbc_filter_time_constant: float = 0.005  # s; MBC's first-order low-pass on its noisy state
  # (name, value) pairs replacing the WBC's gains and weights for base, oracle and MBC alike
  # (`wbc_jax.controller.TUNABLE_FIELDS`), e.g. (("k_xi", 2.0),); () keeps `WBCConfig`'s defaults.
  wbc_overrides: tuple = ()

  def __post_init__(self):
    for name in ("episode_seconds", "command_period", "dcm_termination"):
      if not getattr(self, name) > 0:
        raise ValueError(f"EnvConfig.{name} must be > 0, got {getattr(self, name)!r}")
    for name in ("terrain_roughness", "mbc_filter_time_constant"):
      if not getattr(self, name) >= 0:
        raise ValueError(f"EnvConfig.{name} must be >= 0, got {getattr(self, name)!r}")
    object.__setattr__(self, "wbc_overrides", _wbc_overrides(self.wbc_overrides))

  @property
  def episode_length(self) -> int:
    return int(round(self.episode_seconds / CTRL_DT))


def parse_wbc_overrides(text: str) -> tuple:
  """A command line's `name=value[,name=value]` as `EnvConfig.wbc_overrides` ("": none).

  Raises:
    ValueError: an item is not name=value, or a name or value `EnvConfig` rejects.
  """
  pairs = []
  for item in (t for t in text.split(",") if t.strip()):
    name, sep, value = item.partition("=")
    if not sep:
      raise ValueError(f"WBC overrides are name=value pairs, got {item!r}")
    pairs.append((name.strip(), value))
  return _wbc_overrides(pairs)


def _wbc_overrides(pairs) -> tuple:
  """`EnvConfig.wbc_overrides` as a hashable tuple of (name, float) pairs.

  Accepts a mapping or a sequence of pairs (a JSON list of lists, as an export's config.json holds
  it). Raises `ValueError` on a name outside `wbc_jax.controller.TUNABLE_FIELDS`, a repeated
  name, or a value that is not a finite number >= 0.
  """
  if isinstance(pairs, dict):
    items = list(pairs.items())
  elif isinstance(pairs, (list, tuple)):
    items = list(pairs)
  else:
    raise ValueError(f"EnvConfig.wbc_overrides must be (name, value) pairs, got {pairs!r}")
  out = []
  for item in items:
    if not isinstance(item, (list, tuple)) or len(item) != 2:
      raise ValueError(f"EnvConfig.wbc_overrides must hold (name, value) pairs, got {item!r}")
    name, value = item
    if name not in C.TUNABLE_FIELDS:
      raise ValueError(f"EnvConfig.wbc_overrides: {name!r} is not a tunable WBC field; choose "
                       f"from {C.TUNABLE_FIELDS}")
    if name in dict(out):
      raise ValueError(f"EnvConfig.wbc_overrides: {name!r} is given twice")
    try:
      value = float(value)
    except (TypeError, ValueError):
      value = float("nan")
    if not (np.isfinite(value) and value >= 0):
      raise ValueError(f"EnvConfig.wbc_overrides: {name} must be a finite number >= 0, got "
                       f"{item[1]!r}")
    out.append((str(name), value))
  return tuple(out)


# The env settings that shape the base and oracle torques, which a trained residual policy is tied
# to: `train.run` records them in each export (`policy_settings`), and `train.evaluate` and
# `train.replay` rebuild the env with them (`export_settings`). Exports written before these were
# recorded ran with the values of `LEGACY_POLICY_SETTINGS`.
POLICY_SETTINGS = ("contact_model", "qp_iterations", "wbc_overrides")
LEGACY_POLICY_SETTINGS = {"contact_model": "points", "qp_iterations": 20}


def policy_settings(env: "BipedEnv") -> Dict[str, Any]:
  """The resolved `POLICY_SETTINGS` of `env` (what its WBC actually runs with)."""
  w = getattr(env, "walker", None)
  if w is None:  # an env without the model-based controller
    return {}
  out = {"contact_model": str(w.wbc_cfg.contact_model), "qp_iterations": int(w.wbc_cfg.iterations)}
  if env.config.wbc_overrides:  # recorded only when set, so older exports read the same
    out["wbc_overrides"] = [list(p) for p in env.config.wbc_overrides]
  return out


def export_settings(config: Dict[str, Any]) -> Dict[str, Any]:
  """`BipedEnv` options that reproduce the env an export was trained in.

  Args:
    config: an export's config.json (`train.networks.export_policy`).

  Raises:
    ValueError: its "env" entry is not a mapping of `POLICY_SETTINGS`.
  """
  settings = config.get("env")
  if settings is None:
    return dict(LEGACY_POLICY_SETTINGS)
  if not isinstance(settings, dict) or set(settings) - set(POLICY_SETTINGS):
    raise ValueError(f"the export's env settings {settings!r} are not a mapping of "
                     f"{POLICY_SETTINGS}")
  return dict(settings)


def _reward(w_lambda, d):
  w, lam = w_lambda
  return w * jnp.exp(-lam * d)


def reward_terms(cfg: RewardConfig, e_dcm, e_foot, e_rot, tau, tau_star, tau_prev, terminated):
  """Table III, each term w·exp(−λ d). Returns a dict of () floats."""
  terms = {
      "dcm": _reward(cfg.dcm, jnp.linalg.norm(e_dcm)),
      "foot": _reward(cfg.foot, jnp.linalg.norm(e_foot)),
      "torso_rot": _reward(cfg.torso_rot, jnp.linalg.norm(e_rot)),
      "torque": _reward(cfg.torque, jnp.linalg.norm(tau - tau_star)),
      "smooth": _reward(cfg.smooth, jnp.linalg.norm(tau - tau_prev)),
      "termination": cfg.termination * terminated,
  }
  if not cfg.use_torque_reward:
    terms["torque"] = jnp.zeros_like(terms["torque"])
  return terms


def termination(cfg: EnvConfig, e_dcm, base_height, finite, fall_height):
  """1.0 when ‖e_ξ‖ > `cfg.dcm_termination` (the paper's rule), on a fall, or a non-finite state."""
  bad = (~finite) | (base_height < fall_height) | (jnp.linalg.norm(e_dcm) > cfg.dcm_termination)
  return jnp.where(jnp.isfinite(jnp.linalg.norm(e_dcm)), bad, True).astype(jnp.float32)


class BipedEnv:
  """Algorithm 1 on MJX, with base and oracle torques on device.

  Args:
    robot: a `robots.names()` entry.
    residual: the action is τ_r added to τ_b (BOR, ResRL, IL), else the full torque (OR).
    beta: randomization level (Table I); overrides `config.beta`.
    config: `EnvConfig`.
    randomization: `train.randomize.Randomization` (its beta is replaced by `beta`).
    rewards: `RewardConfig`.
    policy: what `step` applies when used as a scripted policy (see `train.evaluate`); the
      training path uses the action.
  """

  def __init__(self, robot: str = "h1_2", residual: bool = True, beta: Optional[float] = None,
               config: EnvConfig = EnvConfig(), randomization: Optional[R.Randomization] = None,
               rewards: RewardConfig = RewardConfig(), **overrides):
    if overrides:
      config = dataclasses.replace(config, **{k: v for k, v in overrides.items()
                                              if k in {f.name for f in dataclasses.fields(config)}})
      unknown = set(overrides) - {f.name for f in dataclasses.fields(config)}
      if unknown:
        raise ValueError(f"unknown BipedEnv options: {sorted(unknown)}")
    if beta is not None:
      config = dataclasses.replace(config, beta=float(beta))
    randomization = dataclasses.replace(randomization or R.Randomization(), beta=config.beta)
    terrain = robots.Terrain() if config.terrain_roughness <= 0 else robots.Terrain(
        kind="hfield", roughness=config.terrain_roughness)
    self.robot = robots.load(robot, terrain)
    self.robot_name = robot
    self.residual = bool(residual)
    self.config = config
    self.randomization = randomization
    self.rewards = rewards
    self.mj_model = self.robot.mj_model
    self.mjx_model = mjx.put_model(self.mj_model)
    wbc = {"qp_solver": config.qp_solver}
    if config.qp_iterations is not None:  # validated by `WBCConfig.for_robot`
      wbc["iterations"] = int(config.qp_iterations)
    if config.contact_model is not None:  # validated by `WBCConfig.for_robot`
      wbc["contact_model"] = str(config.contact_model)
    wbc.update(config.wbc_overrides)
    self.walker = W.WalkingController.for_robot(self.robot, wbc_overrides=wbc)
    m = self.mj_model
    self._qadr = jnp.array(self.walker.wbc_cfg.actuated_qpos)
    self._dadr = jnp.array(self.walker.wbc_cfg.actuated_dofs)
    self._tau_max = jnp.asarray(self.robot.torque_limits, jnp.float32)
    self._home = jnp.asarray(self.robot.home_qpos, jnp.float32)
    g = self.robot.gait
    frac = np.asarray(config.command_fraction)
    self._cmd_hi = jnp.asarray(np.asarray(g.max_command) * frac, jnp.float32)
    self._cmd_lo = jnp.asarray([g.min_vx * frac[0], -self._cmd_hi[1], -self._cmd_hi[2]],
                               jnp.float32)
    self._fall_z = float(config.fall_height * self.robot.home_qpos[2])
    nu = m.nu
    self._obs_size = 4 * nu + 3 + 6
    self._priv_size = self._obs_size + 3 + 3 + 3 * nu + 3 + 6

  # Env contract --------------------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return self.mj_model.nu

  @property
  def observation_size(self) -> Dict[str, tuple]:
    return {"state": (self._obs_size,), "privileged_state": (self._priv_size,)}

  @property
  def action_scale(self) -> jax.Array:
    return self._tau_max

  @property
  def dt(self) -> float:
    return CTRL_DT

  # Pieces ----------------------------------------------------------------------------------
  def true_model(self, params: R.ModelParams) -> mjx.Model:
    return R.apply_params(self.mjx_model, params)

  def _dynamics(self, model, data, qpos, qvel):
    d = data.replace(qpos=qpos, qvel=qvel)
    d = D.forward_mjx(model, d)
    return D.from_mjx(model, d, self.walker.spec)

  def _errors(self, dyn: D.Dynamics, refs):
    """(e_ξ (3,), e_foot (2, 3), e_rot (3,)) of a dynamics pytree against the references."""
    b = self.walker.wbc_cfg.b
    e_dcm = dyn.com + b * dyn.com_vel - refs.dcm
    e_foot = dyn.foot_pos - refs.foot_pos
    yaw = jnp.arctan2(jnp.sum(jnp.sin(refs.foot_yaw)), jnp.sum(jnp.cos(refs.foot_yaw)))
    e_rot = C.rotation_error(C._rotz(yaw), dyn.torso_rot)
    return e_dcm, e_foot, e_rot

  def _controller(self, dyn, refs, mu):
    tau, diag = C.control(dyn, W.task_references(refs), self.walker.wbc_cfg, mu)
    return tau, diag

  def _base_and_oracle(self, k_noise, k_step, params, data, dyn_true, refs, q_obs, v_obs):
    """Next tick's base torque, the next α and delay, the oracle torque, and both views' errors.

    Base: nominal model, the noisy state (q_obs, v_obs) seen Δt_delay before the tick. Oracle:
    true model and state at the tick (`dyn_true`), divided by the next step's efficiency α.
    """
    qpos_n, qvel_n = R.noisy_state(k_noise, q_obs, v_obs, self.randomization)
    dyn_base = self._dynamics(self.mjx_model, data, qpos_n, qvel_n)
    tau_b, diag_b = self._controller(dyn_base, refs, None)
    alpha, delay = R.sample_step(k_step, self.randomization)
    tau_o, diag_o = self._controller(dyn_true, refs, params.pair_friction[:, 0])
    tau_star = jnp.clip(tau_o / alpha, -self._tau_max, self._tau_max)
    e_dcm_b, e_foot_b, _ = self._errors(dyn_base, refs)
    e_dcm, e_foot, e_rot = self._errors(dyn_true, refs)
    return (qpos_n, qvel_n, tau_b, diag_b, alpha, delay, tau_star, diag_o, e_dcm_b, e_foot_b,
            e_dcm, e_foot, e_rot)

  def _sample_command(self, rng):
    return jax.random.uniform(rng, (3,), minval=self._cmd_lo, maxval=self._cmd_hi)

  def _obs(self, qpos_n, qvel_n, tau_b, tau_prev, e_dcm_b, e_foot_b, data, tau_star, e_dcm,
           e_foot):
    q_n, qd_n = qpos_n[self._qadr], qvel_n[self._dadr]
    actor = jnp.concatenate([q_n, qd_n, tau_b, tau_prev, e_dcm_b, e_foot_b.ravel()])
    # Base velocity in the base frame (MuJoCo's free-joint linear velocity is in the world).
    rot = _quat_to_mat(data.qpos[3:7])
    v_body = rot.T @ data.qvel[:3]
    priv = jnp.concatenate([actor, v_body, data.qvel[3:6], data.qpos[self._qadr],
                            data.qvel[self._dadr], tau_star, e_dcm, e_foot.ravel()])
    clean = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)
    return {"state": clean(actor), "privileged_state": clean(priv)}

  # reset / step ----------------------------------------------------------------------------
  def reset(self, rng: jax.Array) -> State:
    with jax.default_matmul_precision("highest"):  # no TF32 in physics, dynamics or the QPs
      return self._reset(rng)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step of Algorithm 1; `action` is τ_r (residual) or τ (direct), (nu,) Nm."""
    with jax.default_matmul_precision("highest"):
      return self._step(state, action)

  def step_mbc(self, state: State) -> State:
    """The paper's MBC baseline for one control step (see `_step_mbc`), filtering with
    `config.mbc_filter_time_constant`."""
    with jax.default_matmul_precision("highest"):
      return self._step_mbc(state, self.config.mbc_filter_time_constant)

  def _reset(self, rng: jax.Array) -> State:
    k_model, k_cmd, k_noise, k_step, rng = jax.random.split(rng, 5)
    cfg = self.config
    params = (R.sample_params(self.mjx_model, k_model, self.randomization)
              if cfg.randomize_model else R.nominal_params(self.mjx_model))
    model = self.true_model(params)
    data = mjx.make_data(model).replace(qpos=self._home)
    dyn_true = self._dynamics(model, data, data.qpos, data.qvel)
    planner = self.walker.init(dyn_true, 0.0)
    command = self._sample_command(k_cmd)
    planner, refs = self.walker.plan(planner, dyn_true, command, 0.0)
    (qpos_n, qvel_n, tau_b, diag_b, alpha, delay, tau_star, diag_o, e_dcm_b, e_foot_b, e_dcm,
     e_foot, _) = self._base_and_oracle(k_noise, k_step, params, data, dyn_true, refs, data.qpos,
                                        data.qvel)
    zeros = jnp.zeros_like(tau_b)
    obs = self._obs(qpos_n, qvel_n, tau_b, zeros, e_dcm_b, e_foot_b, data, tau_star, e_dcm,
                    e_foot)
    info = {
        "rng": rng, "model_params": params, "planner": planner, "command": command,
        "base_torque": tau_b, "oracle_torque": tau_star, "last_torque": zeros,
        "alpha": alpha, "delay": delay, "time": jnp.zeros(()),
        "fallback_base": diag_b.fallback.astype(jnp.float32),
        "fallback_oracle": diag_o.fallback.astype(jnp.float32),
        # MBC baseline state (`step_mbc`): filtered state and the torque FIFO.
        "mbc_qpos": data.qpos, "mbc_qvel": data.qvel,
        "mbc_fifo": jnp.broadcast_to(tau_b, (SUBSTEPS,) + tau_b.shape),
    }
    metrics = self._zero_metrics()
    return State(data=data, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()), metrics=metrics,
                 info=info)

  def _zero_metrics(self):
    z = jnp.zeros(())
    keys = ["reward/" + k for k in ("dcm", "foot", "torso_rot", "torque", "smooth", "termination")]
    keys += ["return_no_torque", "dcm_error", "foot_error", "base_dcm_error", "qp_fallback_base",
             "qp_fallback_oracle", "terminated", "nonfinite"]
    return {k: z for k in keys}

  def _step(self, state: State, action: jax.Array) -> State:
    info = dict(state.info)
    rng, k_noise, k_step, k_cmd = jax.random.split(info["rng"], 4)
    params = info["model_params"]
    model = self.true_model(params)
    action = jnp.where(jnp.isfinite(action), action, 0.0)
    tau = action + info["base_torque"] if self.residual else action
    tau = jnp.clip(tau, -self._tau_max, self._tau_max)
    data = state.data.replace(ctrl=info["alpha"] * tau)
    n_before = SUBSTEPS - info["delay"]  # substeps before the base policy's observation

    def substep(i, carry):
      d, q_obs, v_obs = carry
      d = mjx.step(model, d)
      take = i + 1 == n_before
      return d, jnp.where(take, d.qpos, q_obs), jnp.where(take, d.qvel, v_obs)

    data, q_obs, v_obs = jax.lax.fori_loop(0, SUBSTEPS, substep,
                                           (data, data.qpos, data.qvel))
    return self._finish(state, info, rng, k_noise, k_step, k_cmd, model, params, data, q_obs,
                        v_obs, tau)

  def _step_mbc(self, state: State, filter_time_constant: float) -> State:
    """The paper's MBC baseline for one control step: the base controller at 1 kHz.

    Each 1 ms substep low-pass filters the noisy state (first order, `filter_time_constant` s),
    runs planner + WBC on the nominal model and that filtered state (unlike `step`, whose planner
    is shared with the oracle and so sees the true touchdowns and DCM, MBC is a stand-alone
    deployed controller and sees nothing privileged), and applies the torque computed Δt_delay
    substeps earlier (a FIFO of the last 5 torques), scaled by α. Same randomization, rewards and
    termination as `step`; the rewards and the reported DCM error are against the true state.
    """
    info = dict(state.info)
    rng, k_noise, k_step, k_cmd, k_sub = jax.random.split(info["rng"], 5)
    params = info["model_params"]
    model = self.true_model(params)
    a = SIM_DT / (filter_time_constant + SIM_DT)
    keys = jax.random.split(k_sub, SUBSTEPS)

    def substep(i, carry):
      d, planner, q_f, v_f, fifo, last = carry
      t_i = info["time"] + i * SIM_DT
      q_n, v_n = R.noisy_state(keys[i], d.qpos, d.qvel, self.randomization)
      q_f = q_f + a * (q_n - q_f)
      q_f = q_f.at[3:7].set(q_f[3:7] / jnp.linalg.norm(q_f[3:7]))
      v_f = v_f + a * (v_n - v_f)
      # The deployed controller's own view: planner (step adjustment, touchdown detection) and
      # WBC both act on the filtered noisy state, on the nominal model.
      dyn_f = self._dynamics(self.mjx_model, d, q_f, v_f)
      planner, refs = self.walker.plan(planner, dyn_f, info["command"], t_i)
      tau_i, _ = self._controller(dyn_f, refs, None)
      fifo = jnp.concatenate([tau_i[None], fifo[:-1]], axis=0)  # fifo[k]: computed k ms ago
      applied = jnp.clip(fifo[info["delay"]], -self._tau_max, self._tau_max)
      d = mjx.step(model, d.replace(ctrl=info["alpha"] * applied))
      return d, planner, q_f, v_f, fifo, applied

    carry = (state.data, info["planner"], info["mbc_qpos"], info["mbc_qvel"], info["mbc_fifo"],
             info["last_torque"])
    data, planner, q_f, v_f, fifo, tau = jax.lax.fori_loop(0, SUBSTEPS, substep, carry)
    info.update(planner=planner, mbc_qpos=q_f, mbc_qvel=v_f, mbc_fifo=fifo)
    # The end-of-step planner view is the last substep's filtered state again (the filter updates
    # at the start of a substep); `_finish` recomputes its dynamics, one forward per control step
    # on this evaluation-only path, rather than carry a `Dynamics` through the loop.
    return self._finish(state, info, rng, k_noise, k_step, k_cmd, model, params, data,
                        data.qpos, data.qvel, tau, planner_view=(q_f, v_f))

  def _finish(self, state, info, rng, k_noise, k_step, k_cmd, model, params, data, q_obs, v_obs,
              tau, planner_view=None):
    """Shared end of a control step: command, planner, base and oracle torques, reward, done.

    The planner advances on the true state, unless `planner_view` = (qpos, qvel) gives the
    state (on the nominal model) it sees instead (MBC's filtered estimate)."""
    t = info["time"] + CTRL_DT

    # Commands every `command_period` seconds.
    period = int(round(self.config.command_period / CTRL_DT))
    tick = jnp.round(t / CTRL_DT).astype(jnp.int32)
    command = jnp.where(tick % period == 0, self._sample_command(k_cmd), info["command"])

    dyn_true = self._dynamics(model, data, data.qpos, data.qvel)
    dyn_plan = (dyn_true if planner_view is None
                else self._dynamics(self.mjx_model, data, *planner_view))
    planner, refs = self.walker.plan(info["planner"], dyn_plan, command, t)

    (qpos_n, qvel_n, tau_b, diag_b, alpha, delay, tau_star, diag_o, e_dcm_b, e_foot_b, e_dcm,
     e_foot, e_rot) = self._base_and_oracle(k_noise, k_step, params, data, dyn_true, refs, q_obs,
                                            v_obs)
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    terminated = termination(self.config, e_dcm, data.qpos[2], finite, self._fall_z)
    # A non-finite state must not leak: the episode ends here, on a clean standing state.
    clean = mjx.make_data(model).replace(qpos=self._home)
    data = jax.tree.map(lambda new, ok: jnp.where(finite, new, ok), data, clean)

    terms = reward_terms(self.rewards, e_dcm, e_foot, e_rot, tau, info["oracle_torque"],
                         info["last_torque"], terminated)
    terms = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), terms)
    reward = sum(terms.values())
    obs = self._obs(qpos_n, qvel_n, tau_b, tau, e_dcm_b, e_foot_b, data, tau_star, e_dcm, e_foot)

    metrics = {"reward/" + k: v for k, v in terms.items()}
    metrics.update({
        "return_no_torque": reward - terms["torque"],
        "dcm_error": jnp.where(finite, jnp.linalg.norm(e_dcm), 0.0),
        "foot_error": jnp.where(finite, jnp.linalg.norm(e_foot, axis=-1).mean(), 0.0),
        "base_dcm_error": jnp.where(finite, jnp.linalg.norm(e_dcm_b), 0.0),
        "qp_fallback_base": diag_b.fallback.astype(jnp.float32),
        "qp_fallback_oracle": diag_o.fallback.astype(jnp.float32),
        "terminated": terminated,
        "nonfinite": (~finite).astype(jnp.float32),
    })
    info.update({
        "rng": rng, "planner": planner, "command": command, "base_torque": tau_b,
        "oracle_torque": tau_star, "last_torque": tau, "alpha": alpha, "delay": delay, "time": t,
        "fallback_base": diag_b.fallback.astype(jnp.float32),
        "fallback_oracle": diag_o.fallback.astype(jnp.float32),
    })
    return state.replace(data=data, obs=obs, reward=reward, done=terminated, metrics=metrics,
                         info=info)


def _quat_to_mat(q):
  w, x, y, z = q
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# Training defaults for the bipeds: 10 s episodes (2000 control steps), rewards of Table III
# (up to ~31 per step) scaled so that the critic's targets stay O(10), and a residual that starts
# small (std = e^-3.5 ≈ 3% of each torque limit) so that early exploration does not topple the base.
# The paper trains one env with many gradient steps per sample; with hundreds of envs we keep that
# ratio up with 16 epochs of 4 minibatches (64 Adam steps per rollout) and a larger step size. The
# std is capped at 5% of each torque limit: the NLL of eq. 8 sets it to the RMS error of the mean,
# and early on, with falls in the data, that would mean exploring with O(10%) of the limits on
# every joint, which topples the robot. Evaluations (`--set num_evals=N`) follow the paper's
# protocol: 5 s episodes (1000 steps).
PPO_DEFAULTS = {"episode_length": EnvConfig().episode_length, "reward_scaling": 0.01,
                "network.init_log_std": -3.5, "network.max_log_std": -3.0, "num_minibatches": 4,
                "num_updates_per_batch": 16, "learning_rate": 5e-4, "checkpoint_every": 25,
                "eval_length": 1000, "eval_episodes": 128}

for _name in ("kangaroo", "h1_2", "bruce"):
  envs.register(_name, lambda _n=_name, **kw: BipedEnv(_n, **kw), ppo_defaults=PPO_DEFAULTS)
