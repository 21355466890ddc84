"""The paper's MBC baseline: the model-based controller alone, at 1 kHz, as deployed.

`MBC(env)` wraps a `BipedEnv` into a policy-free env (`step(state, action)` ignores the action):
each 1 ms substep low-pass filters the noisy state (first order, `EnvConfig.
mbc_filter_time_constant`), runs planner + WBC on the nominal model and that filtered state
(unlike `BipedEnv.step`, whose planner is shared with the oracle and so sees the true touchdowns
and DCM, MBC is a stand-alone deployed controller and sees nothing privileged), and applies the
torque computed Δt_delay substeps earlier (a FIFO of the last 5 torques), scaled by α. Same
randomization, rewards and termination as the env; the rewards and the reported DCM error are
against the true state. The filter and the FIFO live in this wrapper's own `info` keys.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from mujoco import mjx

from train.envs import biped
from train.wrappers import State, Wrapper

INFO_KEYS = ("mbc_qpos", "mbc_qvel", "mbc_fifo")


class MBC(Wrapper):
  """MBC on `env` (a `BipedEnv`), filtering with `filter_time_constant` s (default: the env
  config's)."""

  def __init__(self, env: biped.BipedEnv, filter_time_constant: float | None = None):
    super().__init__(env)
    tc = env.config.mbc_filter_time_constant if filter_time_constant is None else (
        filter_time_constant)
    if not tc >= 0:
      raise ValueError(f"the MBC filter time constant must be >= 0, got {tc!r}")
    self.filter_time_constant = float(tc)

  def reset(self, rng: jax.Array, beta: Optional[jax.Array] = None) -> State:
    state = self.env.reset(rng, beta)
    data, tau_b = state.data, state.info["base_torque"]
    return state.replace(info={
        **state.info, "mbc_qpos": data.qpos, "mbc_qvel": data.qvel,
        "mbc_fifo": jnp.broadcast_to(tau_b, (biped.SUBSTEPS,) + tau_b.shape)})

  def step(self, state: State, action: jax.Array = None) -> State:
    """One control step (5 MBC substeps); `action` is ignored."""
    with jax.default_matmul_precision("highest"):
      return self._step(state)

  def _step(self, state: State) -> State:
    env, tick = self.env, self.env.tick
    info = state.info
    clock = tick.next_clock(info, extra=1)  # the extra key: MBC's per-substep noise
    k_sub = clock.extra[0]
    model = env.true_model(info["model_params"])
    physics_model = env.true_physics_model(info["model_params"])
    a = biped.SIM_DT / (self.filter_time_constant + biped.SIM_DT)
    keys = jax.random.split(k_sub, biped.SUBSTEPS)

    def substep(i, carry):
      d, planner, q_f, v_f, fifo, last = carry
      t_i = info["time"] + i * biped.SIM_DT
      q_n, v_n = tick.observe(keys[i], d.qpos, d.qvel, clock.beta)
      q_f = q_f + a * (q_n - q_f)
      q_f = q_f.at[3:7].set(q_f[3:7] / jnp.linalg.norm(q_f[3:7]))
      v_f = v_f + a * (v_n - v_f)
      # The deployed controller's own view: planner (step adjustment, touchdown detection) and
      # WBC both act on the filtered noisy state, on the nominal model.
      dyn_f = env.dynamics(env.mjx_model, d, q_f, v_f)
      planner, refs = env.walker.plan(planner, dyn_f, info["command"], t_i)
      tau_i, _ = tick.controller(dyn_f, refs, None)
      fifo = jnp.concatenate([tau_i[None], fifo[:-1]], axis=0)  # fifo[k]: computed k ms ago
      applied = jnp.clip(fifo[info["delay"]], -tick.torque_limits, tick.torque_limits)
      d = mjx.step(physics_model, d.replace(ctrl=info["alpha"] * applied))
      return d, planner, q_f, v_f, fifo, applied

    carry = (state.data, info["planner"], info["mbc_qpos"], info["mbc_qvel"], info["mbc_fifo"],
             info["last_torque"])
    data, planner, q_f, v_f, fifo, tau = jax.lax.fori_loop(0, biped.SUBSTEPS, substep, carry)
    state = state.replace(info={**info, "planner": planner, "mbc_qpos": q_f, "mbc_qvel": v_f,
                                "mbc_fifo": fifo})
    # The end-of-step planner view is the last substep's filtered state again (the filter updates
    # at the start of a substep): its dynamics are computed once more, one forward per control
    # step on this evaluation-only path, rather than carried through the loop.
    dyn_plan = env.dynamics(env.mjx_model, data, q_f, v_f)
    return env.finish_step(state, clock, model, data, data.qpos, data.qvel, tau,
                           dyn_plan=dyn_plan)
