"""One control tick of the paper's Algorithm 1, shared by every physics engine.

`BipedEnv` (MJX, inside `jit`/`vmap`) and `train.replay` (C MuJoCo on the host) both advance an
episode the same way, and differ only in how they step the physics and compute the dynamics:

    clock = tick.next_clock(info)                     # keys, time, command (every 2 s)
    tau = tick.torque(action, info["base_torque"])    # clip(τ_b + τ_r) or clip(τ)
    ... engine: 5 substeps of α·τ at 1 kHz, keeping the true state Δt_delay before the tick ...
    qpos_n, qvel_n = tick.observe(clock.k_noise, q_obs, v_obs, clock.beta)  # Table I noise
    ... engine: dyn_true (true model, true state), dyn_base (nominal model, noisy state) ...
    out = tick(clock, planner, dyn_true, dyn_base, ...)    # planner, τ_b, α, Δt, τ*, reward
    info = out.info(clock, tau)

Everything here is pure JAX on single-env arrays; the engines jit it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp

from train.envs import randomize
from train.envs import rewards as rewards_lib
from wbc_jax import controller
from wbc_jax import dynamics
from wbc_jax import walking


class Clock(NamedTuple):
  """The random streams and the time of one tick.

  Attributes:
    rng: the episode's key after this tick.
    k_noise: key of the sensor noise on the base policy's view.
    k_step: key of α and Δt_delay of the step that follows the tick.
    t: () time of the tick (s).
    command: (3,) (vx, vy, wz) in effect.
    beta: () randomization level β of the episode (Table I): the scale of its sensor noise and
      motor efficiency, and of its model draw at reset.
    extra: further keys of this step for the caller's own streams (`next_clock(extra=n)`).
  """
  rng: jax.Array
  k_noise: jax.Array
  k_step: jax.Array
  t: jax.Array
  command: jax.Array
  beta: jax.Array
  extra: tuple = ()


class TickOut(NamedTuple):
  """What a tick decides for the step that follows it, and how the step before it scored.

  Attributes:
    planner: `mjx_dcm.PlannerState` after the tick.
    base_torque: (nu,) τ_b from the nominal model at the noisy, delayed state.
    oracle_torque: (nu,) τ* = π_*(M′, s) / α, clipped (zeros without the oracle).
    alpha: () motor efficiency of the next step.
    delay: () int32 substeps between the base policy's observation and the next tick.
    obs: {"state": actor observation, "privileged_state": critic observation}.
    reward: () Table III reward of the step that ended at this tick.
    terminated: () 1.0 when that step ended the episode.
    metrics: dict of () floats (reward terms, tracking errors, QP fallbacks, ...).
    foot_error: (2,) ‖e_foot‖ of each foot (m).
  """
  planner: Any
  base_torque: jax.Array
  oracle_torque: jax.Array
  alpha: jax.Array
  delay: jax.Array
  obs: Dict[str, jax.Array]
  reward: jax.Array
  terminated: jax.Array
  metrics: Dict[str, jax.Array]
  foot_error: jax.Array

  def info(self, clock: Clock, tau: jax.Array) -> Dict[str, Any]:
    """The env's per-step info after this tick, `tau` being the torque just applied."""
    return {
        "rng": clock.rng, "planner": self.planner, "command": clock.command,
        "base_torque": self.base_torque, "oracle_torque": self.oracle_torque,
        "last_torque": tau, "alpha": self.alpha, "delay": self.delay, "time": clock.t,
        "fallback_base": self.metrics["qp_fallback_base"],
        "fallback_oracle": self.metrics["qp_fallback_oracle"], "beta": clock.beta,
    }


METRICS = tuple("reward/" + k for k in rewards_lib.TERMS) + (
    "return_no_torque", "dcm_error", "foot_error", "base_dcm_error", "qp_fallback_base",
    "qp_fallback_oracle", "terminated", "nonfinite") + tuple(
        f"qp_fallback_{who}_{why}" for who in ("base", "oracle")
        for why in controller.REJECTION_REASONS)  # 1.0 where that reason rejected the QP


def quat_to_mat(q):
  """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
  w, x, y, z = q
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclasses.dataclass(frozen=True, eq=False)
class Tick:
  """The control tick of one robot's env (see the module docstring).

  Attributes:
    walker: planner + WBC bound to the robot.
    randomization: Table I at the env's β.
    rewards: Table III.
    dcm_termination: ‖e_ξ‖ (m) that ends an episode.
    fall_height: base height (m) under which an episode ends.
    command_period: control ticks between command draws.
    command_low, command_high: (3,) bounds of the uniform command draw.
    torque_limits: (nu,) |τ| limits (N·m).
    actuated_qpos, actuated_dofs: (nu,) qpos / qvel addresses of the actuated joints.
  """
  walker: walking.WalkingController
  randomization: randomize.Randomization
  rewards: rewards_lib.RewardConfig
  dcm_termination: float
  fall_height: float
  command_period: int
  command_low: jax.Array
  command_high: jax.Array
  torque_limits: jax.Array
  actuated_qpos: jax.Array
  actuated_dofs: jax.Array

  # Streams ---------------------------------------------------------------------------------
  def sample_command(self, rng: jax.Array) -> jax.Array:
    return jax.random.uniform(rng, (3,), minval=self.command_low, maxval=self.command_high)

  def first_clock(self, rng: jax.Array, beta: Optional[jax.Array] = None):
    """(key of the model draw, `Clock` of the tick at t = 0) of an episode started from `rng`,
    at randomization level `beta` (default: the env's)."""
    k_model, k_cmd, k_noise, k_step, rng = jax.random.split(rng, 5)
    beta = jnp.asarray(self.randomization.beta if beta is None else beta, jnp.float32)
    return k_model, Clock(rng, k_noise, k_step, jnp.zeros(()), self.sample_command(k_cmd), beta)

  def next_clock(self, info: Dict[str, Any], extra: int = 0) -> Clock:
    """The `Clock` of the tick that ends the step starting from `info` (the last tick's), with
    `extra` more keys split off the same stream."""
    rng, k_noise, k_step, k_cmd, *more = jax.random.split(info["rng"], 4 + extra)
    t = info["time"] + walking.CTRL_DT
    tick = jnp.round(t / walking.CTRL_DT).astype(jnp.int32)
    command = jnp.where(tick % self.command_period == 0, self.sample_command(k_cmd),
                        info["command"])
    beta = info["beta"] if "beta" in info else jnp.float32(self.randomization.beta)
    return Clock(rng, k_noise, k_step, t, command, beta, tuple(more))

  def torque(self, action: jax.Array, base_torque: jax.Array, residual: bool) -> jax.Array:
    """The step's torque: clip(τ_b + τ_r) (residual) or clip(τ); a non-finite action is 0."""
    action = jnp.where(jnp.isfinite(action), action, 0.0)
    tau = action + base_torque if residual else action
    return jnp.clip(tau, -self.torque_limits, self.torque_limits)

  def observe(self, k_noise: jax.Array, qpos: jax.Array, qvel: jax.Array,
              beta: Optional[jax.Array] = None):
    """The base policy's noisy view (qpos (nq,), qvel (nv,)) of the true state, at level `beta`
    (`Clock.beta`; default: the env's)."""
    return randomize.noisy_state(k_noise, qpos, qvel, self.randomization, beta)

  # Controllers -----------------------------------------------------------------------------
  def controller(self, dyn: dynamics.Dynamics, refs, mu=None):
    """The WBC's (torques (nu,), Diagnostics) for `dyn` tracking the planner's `refs`."""
    return controller.control(dyn, walking.task_references(refs), self.walker.wbc_cfg, mu)

  def errors(self, dyn: dynamics.Dynamics, refs):
    """(e_ξ (3,), e_foot (2, 3), e_rot (3,)) of a dynamics pytree against the references."""
    e_dcm = dyn.com + self.walker.wbc_cfg.b * dyn.com_vel - refs.dcm
    e_foot = dyn.foot_pos - refs.foot_pos
    yaw = jnp.arctan2(jnp.sum(jnp.sin(refs.foot_yaw)), jnp.sum(jnp.cos(refs.foot_yaw)))
    e_rot = controller.rotation_error(controller.rotz(yaw), dyn.torso_rot)
    return e_dcm, e_foot, e_rot

  def observation(self, qpos_n, qvel_n, tau_b, tau_prev, e_dcm_b, e_foot_b, qpos, qvel, tau_star,
                  e_dcm, e_foot) -> Dict[str, jax.Array]:
    """The actor's view (noisy, nominal) and the critic's (privileged: the true state)."""
    actor = jnp.concatenate([qpos_n[self.actuated_qpos], qvel_n[self.actuated_dofs], tau_b,
                             tau_prev, e_dcm_b, e_foot_b.ravel()])
    # Base velocity in the base frame (MuJoCo's free-joint linear velocity is in the world).
    v_body = quat_to_mat(qpos[3:7]).T @ qvel[:3]
    priv = jnp.concatenate([actor, v_body, qvel[3:6], qpos[self.actuated_qpos],
                            qvel[self.actuated_dofs], tau_star, e_dcm, e_foot.ravel()])
    clean = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)
    return {"state": clean(actor), "privileged_state": clean(priv)}

  # The tick --------------------------------------------------------------------------------
  def __call__(self, clock: Clock, planner, dyn_true: dynamics.Dynamics,
               dyn_base: dynamics.Dynamics, mu: jax.Array, qpos: jax.Array, qvel: jax.Array,
               qpos_n: jax.Array, qvel_n: jax.Array, tau: jax.Array, tau_prev: jax.Array,
               oracle_prev: jax.Array, finite: jax.Array,
               dyn_plan: Optional[dynamics.Dynamics] = None,
               with_oracle: bool = True) -> TickOut:
    """One tick at `clock.t`.

    Args:
      clock: this tick's streams (`first_clock` or `next_clock`).
      planner: `mjx_dcm.PlannerState` of the last tick.
      dyn_true: `Dynamics` of the true model M′ at the true state.
      dyn_base: `Dynamics` of the nominal model at the noisy state seen Δt_delay before the tick.
      mu: (npair,) true floor friction (the oracle's).
      qpos, qvel: (nq,), (nv,) the true state at the tick.
      qpos_n, qvel_n: the base policy's noisy view (`observe`).
      tau, tau_prev: (nu,) the torque of the step that ended here and of the one before.
      oracle_prev: (nu,) τ* of the last tick (R_τ's target for `tau`).
      finite: () bool, the true state is finite.
      dyn_plan: the state the planner sees (default `dyn_true`; MBC plans on its own estimate).
      with_oracle: also solve the oracle's QP (static).
    """
    planner, refs = self.walker.plan(planner, dyn_true if dyn_plan is None else dyn_plan,
                                     clock.command, clock.t)
    tau_b, diag_b = self.controller(dyn_base, refs, None)
    alpha, delay = randomize.sample_step(clock.k_step, self.randomization, clock.beta)
    if with_oracle:
      tau_o, diag_o = self.controller(dyn_true, refs, mu)
      tau_star = jnp.clip(tau_o / alpha, -self.torque_limits, self.torque_limits)
      fallback_oracle = diag_o.fallback.astype(jnp.float32)
      rejected_oracle = diag_o.rejected.astype(jnp.float32)
    else:
      tau_star, fallback_oracle = jnp.zeros_like(tau_b), jnp.zeros(())
      rejected_oracle = jnp.zeros((len(controller.REJECTION_REASONS),))
    e_dcm_b, e_foot_b, _ = self.errors(dyn_base, refs)
    e_dcm, e_foot, e_rot = self.errors(dyn_true, refs)
    terminated = rewards_lib.termination(self.dcm_termination, e_dcm, qpos[2], finite,
                                         self.fall_height)
    terms = rewards_lib.reward_terms(self.rewards, e_dcm, e_foot, e_rot, tau, oracle_prev,
                                     tau_prev, terminated)
    terms = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), terms)
    reward = sum(terms.values())
    obs = self.observation(qpos_n, qvel_n, tau_b, tau, e_dcm_b, e_foot_b, qpos, qvel, tau_star,
                           e_dcm, e_foot)
    foot_error = jnp.linalg.norm(e_foot, axis=-1)
    metrics = {"reward/" + k: v for k, v in terms.items()}
    metrics.update({
        "return_no_torque": reward - terms["torque"],
        "dcm_error": jnp.where(finite, jnp.linalg.norm(e_dcm), 0.0),
        "foot_error": jnp.where(finite, foot_error.mean(), 0.0),
        "base_dcm_error": jnp.where(finite, jnp.linalg.norm(e_dcm_b), 0.0),
        "qp_fallback_base": diag_b.fallback.astype(jnp.float32),
        "qp_fallback_oracle": fallback_oracle,
        "terminated": terminated,
        "nonfinite": (~finite).astype(jnp.float32),
    })
    for i, why in enumerate(controller.REJECTION_REASONS):
      metrics[f"qp_fallback_base_{why}"] = diag_b.rejected[i].astype(jnp.float32)
      metrics[f"qp_fallback_oracle_{why}"] = rejected_oracle[i]
    return TickOut(planner, tau_b, tau_star, alpha, delay, obs, reward, terminated, metrics,
                   foot_error)
