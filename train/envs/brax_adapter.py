"""Adapts a Brax env (array observations, no torques) to the `train.envs` contract."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from train.wrappers import State


class BraxEnv:
  """Wraps an unwrapped `brax.envs.Env`.

  obs becomes {"state": obs, "privileged_state": obs}; base and oracle torques are zero (so
  w_sup must be 0 for a meaningful run); actions are clipped to Brax's [-1, 1] and action_scale
  is 1. `data` holds the whole Brax state.
  """

  def __init__(self, env):
    self.brax_env = env

  @classmethod
  def from_name(cls, name: str, **kwargs) -> "BraxEnv":
    from brax import envs as brax_envs  # pylint: disable=g-import-not-at-top
    return cls(brax_envs.get_environment(name, **kwargs))

  @property
  def action_size(self) -> int:
    return self.brax_env.action_size

  @property
  def observation_size(self):
    n = self.brax_env.observation_size
    return {"state": (n,), "privileged_state": (n,)}

  @property
  def action_scale(self) -> jax.Array:
    return jnp.ones((self.action_size,))

  def _wrap(self, s, info=None) -> State:
    zeros = jnp.zeros((self.action_size,))
    info = dict(info or {}, base_torque=zeros, oracle_torque=zeros)
    return State(data=s, obs={"state": s.obs, "privileged_state": s.obs}, reward=s.reward,
                 done=s.done, metrics=dict(s.metrics), info=info)

  def reset(self, rng: jax.Array) -> State:
    return self._wrap(self.brax_env.reset(rng))

  def step(self, state: State, action: jax.Array) -> State:
    s = self.brax_env.step(state.data, jnp.clip(action, -1.0, 1.0))
    return self._wrap(s, state.info)
