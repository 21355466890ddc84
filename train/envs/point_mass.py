"""A tiny env with a known oracle: a unit point mass in `dim` dimensions driven to the origin.

  tau*   = m' (-kp x - kd v) + oracle_bias   the oracle knows the true mass m' (and, with
                                             `oracle_bias`, is biased)
  tau_b  = base_gain (-kp x - kd v) + bias   the base policy is weak and biased

so the residual target tau* - tau_b is a fixed linear function of (x, v) (for beta = 0, where
m' = 1). It exercises the whole training path in seconds on a CPU.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from train.wrappers import State


@dataclasses.dataclass(frozen=True)
class PointMassConfig:
  """Point-mass task settings.

  Attributes:
    dim: number of joints / actuated axes (nu).
    beta: mass randomization strength, m' = 1 + beta * U(-0.5, 0.5) per episode.
    torque_limit: |tau| limit per axis (N), the action scale.
    dt: time step (s).
    kp, kd: oracle gains.
    base_gain, bias: base policy = base_gain * nominal PD + bias.
    oracle_bias: a constant torque added to the oracle's (N): a biased oracle holds the mass
      off the origin, where the reward peaks, so that only the RL term can do better than it.
    torque_reward: add R_tau = exp(-|tau - tau*|) (the paper's R_tau, kept by ResRL).
    max_position: |x| beyond which the episode terminates early.
  """
  dim: int = 2
  beta: float = 0.0
  torque_limit: float = 4.0
  dt: float = 0.05
  kp: float = 4.0
  kd: float = 3.0
  base_gain: float = 0.5
  bias: float = 0.5
  oracle_bias: float = 0.0
  torque_reward: bool = True
  max_position: float = 2.0

  def __post_init__(self):
    if self.dim < 1:
      raise ValueError(f"PointMassConfig.dim must be >= 1, got {self.dim}")
    if not (0 <= self.beta < 2):
      raise ValueError(f"PointMassConfig.beta must lie in [0, 2), got {self.beta}")
    if not self.torque_limit > 0 or not self.dt > 0:
      raise ValueError("PointMassConfig.torque_limit and dt must be > 0")


class PointMassOracle:
  """Point mass regulation with base and oracle torques (a quick CPU check of the learner).

  Args:
    config: `PointMassConfig`.
    residual: the action is a residual added to tau_b (else the full torque).
  """

  def __init__(self, config: PointMassConfig = PointMassConfig(), residual: bool = True):
    self.config = config
    self.dim = int(config.dim)
    self.residual = bool(residual)
    self.beta = float(config.beta)
    self.torque_limit = float(config.torque_limit)
    self.dt, self.kp, self.kd = float(config.dt), float(config.kp), float(config.kd)
    self.base_gain, self.bias = float(config.base_gain), float(config.bias)
    self.oracle_bias = float(config.oracle_bias)
    self.torque_reward = bool(config.torque_reward)
    self.max_position = float(config.max_position)

  @property
  def action_size(self) -> int:
    return self.dim

  @property
  def observation_size(self):
    return {"state": (3 * self.dim,), "privileged_state": (4 * self.dim + 1,)}

  @property
  def action_scale(self) -> jax.Array:
    return jnp.full((self.dim,), self.torque_limit)

  def torques(self, x: jax.Array, v: jax.Array, mass: jax.Array):
    """(base_torque, oracle_torque), each (dim,), for position x and velocity v."""
    pd = -self.kp * x - self.kd * v
    return self.base_gain * pd + self.bias, mass * pd + self.oracle_bias

  def _obs(self, x, v, mass, base, oracle):
    state = jnp.concatenate([x, v, base])
    return {"state": state,
            "privileged_state": jnp.concatenate([state, oracle, mass[None]])}

  def reset(self, rng: jax.Array) -> State:
    k_x, k_v, k_m, rng = jax.random.split(rng, 4)
    x = jax.random.uniform(k_x, (self.dim,), minval=-1.0, maxval=1.0)
    v = jax.random.uniform(k_v, (self.dim,), minval=-0.5, maxval=0.5)
    mass = 1.0 + self.beta * jax.random.uniform(k_m, (), minval=-0.5, maxval=0.5)
    base, oracle = self.torques(x, v, mass)
    zero = jnp.zeros(())
    return State(data={"x": x, "v": v, "mass": mass}, obs=self._obs(x, v, mass, base, oracle),
                 reward=zero, done=zero,
                 metrics={"position_error": zero, "torque_error": zero},
                 info={"base_torque": base, "oracle_torque": oracle, "rng": rng})

  def step(self, state: State, action: jax.Array) -> State:
    x, v, mass = state.data["x"], state.data["v"], state.data["mass"]
    base, oracle = state.info["base_torque"], state.info["oracle_torque"]
    tau = base + action if self.residual else action
    tau = jnp.clip(tau, -self.torque_limit, self.torque_limit)
    v = v + self.dt * tau / mass
    x = x + self.dt * v
    position_error = jnp.linalg.norm(x)
    torque_error = jnp.linalg.norm(tau - oracle)
    reward = jnp.exp(-2.0 * position_error)
    if self.torque_reward:
      reward = reward + jnp.exp(-torque_error)
    terminated = position_error > self.max_position
    reward = reward - 10.0 * terminated
    base, oracle = self.torques(x, v, mass)
    info = dict(state.info, base_torque=base, oracle_torque=oracle)
    return state.replace(data={"x": x, "v": v, "mass": mass},
                         obs=self._obs(x, v, mass, base, oracle), reward=reward,
                         done=terminated.astype(jnp.float32),
                         metrics={"position_error": position_error,
                                  "torque_error": torque_error},
                         info=info)
