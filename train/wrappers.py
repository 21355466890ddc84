"""Training wrappers: episode limits, auto-reset and batching.

Brax's `brax.envs.wrappers.training` expects a `pipeline_state` field; the envs in this project follow
MuJoCo Playground and name it `data`. These wrappers keep Brax's conventions (the `steps`,
`truncation`, `episode_done` and `episode_metrics` info keys) on that `State`. They wrap a single
env; `VmapWrapper` goes outermost, so every other wrapper sees scalar `done`.

The env contract (see `train.envs`): `reset(rng, *args) -> State`, `step(state, action) -> State`,
attributes `action_size`, `observation_size` (a dict of shapes) and `action_scale` ((nu,) torque
limits), and `State.info` holding `base_torque` (nu,), `oracle_torque` (nu,) for the observation in
`State.obs`.

Extra `reset` arguments (a traced randomization level β, `BipedEnv.reset(rng, beta)`) pass through
every wrapper to the env, unbatched: one compiled program then serves every level. They apply to
the first reset; Brax's auto-reset restarts from that state, so its episodes keep them.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

from flax import struct
import jax
import jax.numpy as jnp
from mujoco import mjx


# Info keys owned by the wrappers; everything else in `info` belongs to the env and is reset with it.
WRAPPER_INFO_KEYS = ("steps", "truncation", "episode_done", "episode_metrics", "first_data",
                     "first_obs", "first_info", "reset_rng")


@struct.dataclass
class State:
  """Env state, Playground style.

  Attributes:
    data: the simulator state (e.g. `mjx.Data`), any pytree.
    obs: `{"state": (obs_size,), "privileged_state": (priv_size,)}`.
    reward: () reward of the step that produced this state.
    done: () 1.0 when the episode ended on that step (termination or time limit).
    metrics: dict of () floats, summed per episode by `EpisodeWrapper`.
    info: dict; see the module docstring for the keys training reads.
  """
  data: Any
  obs: Dict[str, jax.Array]
  reward: jax.Array
  done: jax.Array
  metrics: Dict[str, jax.Array] = struct.field(default_factory=dict)
  info: Dict[str, Any] = struct.field(default_factory=dict)


def where_data(cond: jax.Array, new: Any, old: Any) -> Any:
  """One env's simulator state: `new` where `cond` (a scalar), else `old`.

  An `mjx.Data` merges as its implementation needs (`mjx.Data.where`): MuJoCo Warp keeps the
  contacts of all envs in one pool, which belongs to no env and stays `old`'s.
  """
  if isinstance(old, mjx.Data):
    return old.where(cond, new)
  return jax.tree.map(lambda a, b: jnp.where(cond, a, b), new, old)


def where_state(cond: jax.Array, new: State, old: State) -> State:
  """One env's `State`: `new` where `cond` (a scalar), else `old` (its data by `where_data`)."""
  rest = jax.tree.map(lambda a, b: jnp.where(cond, a, b), new.replace(data=None),
                      old.replace(data=None))
  return rest.replace(data=where_data(cond, new.data, old.data))


class Wrapper:
  """Forwards attributes to the wrapped env."""

  def __init__(self, env):
    self.env = env

  def reset(self, rng: jax.Array, *args) -> State:
    return self.env.reset(rng, *args)

  def step(self, state: State, action: jax.Array) -> State:
    return self.env.step(state, action)

  @property
  def unwrapped(self):
    return getattr(self.env, "unwrapped", self.env)

  def __getattr__(self, name):
    if name == "env":
      raise AttributeError(name)
    return getattr(self.env, name)


def _env_info(info: Dict[str, Any]) -> Dict[str, Any]:
  return {k: v for k, v in info.items() if k not in WRAPPER_INFO_KEYS}


class EpisodeWrapper(Wrapper):
  """Ends episodes after `episode_length` env steps and sums per-episode metrics.

  `info["truncation"]` is 1.0 on the step where the time limit (not a termination) ended the
  episode. `info["episode_metrics"]` holds `return`, `length` and each `metrics` key summed over
  the episode; on a step with `done` it holds the finished episode's totals, and it restarts from
  zero on the next step.
  """

  def __init__(self, env, episode_length: int, action_repeat: int = 1):
    super().__init__(env)
    self.episode_length = int(episode_length)
    self.action_repeat = int(action_repeat)

  def reset(self, rng: jax.Array, *args) -> State:
    state = self.env.reset(rng, *args)
    zero = jnp.zeros(())
    info = dict(state.info)
    info["steps"] = zero
    info["truncation"] = zero
    info["episode_done"] = zero
    info["episode_metrics"] = {"return": zero, "length": zero,
                               **{k: zero for k in state.metrics}}
    return state.replace(info=info)

  def step(self, state: State, action: jax.Array) -> State:
    def f(s, _):
      ns = self.env.step(s, action)
      return ns, ns.reward

    state, rewards = jax.lax.scan(f, state, (), self.action_repeat)
    reward = jnp.sum(rewards, axis=0)
    info = dict(state.info)
    steps = info["steps"] + self.action_repeat
    time_up = steps >= self.episode_length
    done = jnp.where(time_up, 1.0, state.done)
    # A termination on the last step counts as a termination, not a truncation.
    info["truncation"] = jnp.where(time_up, 1.0 - state.done, 0.0)
    info["steps"] = steps
    keep = 1.0 - info["episode_done"]
    ep = dict(info["episode_metrics"])
    ep["return"] = ep["return"] * keep + reward
    ep["length"] = ep["length"] * keep + self.action_repeat
    for k, v in state.metrics.items():
      ep[k] = ep[k] * keep + v
    info["episode_metrics"] = ep
    info["episode_done"] = done
    return state.replace(reward=reward, done=done, info=info)


class AutoResetWrapper(Wrapper):
  """Resets an env in place on the step where it is done.

  With `full_reset=False` (Brax's convention) a finished env restarts from the state its first
  `reset` produced, which is free. If the env keeps its own PRNG key in `info["rng"]`, the new
  episode continues that key instead of replaying the first episode's, so its noise, delays and
  commands are fresh draws (the model randomization drawn at the first reset stays). With
  `full_reset=True` every step also computes a fresh `reset` from a per-env key and selects it
  where done, so each episode gets new initial-state and model randomization, at the price of one
  `reset` per step.

  The returned state keeps `done`, `reward` and `info["truncation"]` of the finished step, while
  `data`, `obs` and the env's own info keys (e.g. `base_torque`, `oracle_torque`) belong to the new
  episode, so the next action is computed from the new episode's observation.
  """

  def __init__(self, env, full_reset: bool = False):
    super().__init__(env)
    self.full_reset = bool(full_reset)

  def reset(self, rng: jax.Array, *args) -> State:
    if args and self.full_reset:
      raise ValueError("AutoResetWrapper(full_reset=True) draws every episode's reset anew and "
                       "takes no extra reset arguments")
    rng, reset_rng = jax.random.split(rng)
    state = self.env.reset(rng, *args)
    info = dict(state.info)
    if self.full_reset:
      info["reset_rng"] = reset_rng
    else:
      info["first_data"] = state.data
      info["first_obs"] = state.obs
      info["first_info"] = _env_info(state.info)
    return state.replace(info=info)

  def step(self, state: State, action: jax.Array) -> State:
    state = self.env.step(state, action)
    info = dict(state.info)
    if self.full_reset:
      rng, key = jax.random.split(info["reset_rng"])
      fresh = self.env.reset(key)
      info["reset_rng"] = rng
      new_data, new_obs, new_info = fresh.data, fresh.obs, _env_info(fresh.info)
    else:
      new_data, new_obs, new_info = info["first_data"], info["first_obs"], info["first_info"]
      if "rng" in new_info and "rng" in info:
        new_info = dict(new_info, rng=jax.random.fold_in(info["rng"], 1))
    where = lambda a, b: jnp.where(state.done > 0, a, b)
    data = where_data(state.done > 0, new_data, state.data)
    obs = jax.tree.map(where, new_obs, state.obs)
    info.update(jax.tree.map(where, new_info, _env_info(info)))
    info["steps"] = jnp.where(state.done > 0, 0.0, info["steps"])
    return state.replace(data=data, obs=obs, info=info)


class VmapWrapper(Wrapper):
  """Batches a single env over a leading axis of keys / states / actions (`jax.vmap`)."""

  def __init__(self, env, batch_size: Optional[int] = None):
    super().__init__(env)
    self.batch_size = batch_size

  def reset(self, rng: jax.Array, *args) -> State:
    if self.batch_size is not None:
      rng = jax.random.split(rng, self.batch_size)
    return jax.vmap(self.env.reset, in_axes=(0,) + (None,) * len(args))(rng, *args)

  def step(self, state: State, action: jax.Array) -> State:
    return jax.vmap(self.env.step)(state, action)


def wrap_for_training(env, episode_length: int, action_repeat: int = 1,
                      full_reset: bool = False) -> VmapWrapper:
  """`VmapWrapper(AutoResetWrapper(EpisodeWrapper(env)))`, Brax's training stack.

  `reset` of the result takes keys of shape (B, 2) (and any extra reset arguments, shared by the
  batch) and returns a batch of B states.
  """
  env = EpisodeWrapper(env, episode_length, action_repeat)
  env = AutoResetWrapper(env, full_reset=full_reset)
  return VmapWrapper(env)
