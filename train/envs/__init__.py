"""Env registry: `train.envs.make(name, **kwargs)`.

An env follows the Brax / MuJoCo Playground interface, for a single (unbatched) env:

  env.reset(rng) -> State            env.step(state, action) -> State

with `State` = `train.wrappers.State(data, obs, reward, done, metrics, info)` (any
`flax.struct.dataclass` with these fields works) and

  obs  = {"state": (obs_size,) actor observation, "privileged_state": (priv_size,) critic's}
  info["base_torque"]    (nu,) tau_b for the state whose obs this is (N·m)
  info["oracle_torque"]  (nu,) tau* for that state (N·m); the supervised target is
                         tau* - tau_b (residual methods) or tau* (`or`)
  metrics                dict of () floats; "success" (1.0 at the end of a successful episode)
                         is optional, otherwise success = ended by the time limit
  env.action_size        nu
  env.observation_size   {"state": (obs_size,), "privileged_state": (priv_size,)}
  env.action_scale       (nu,) torque limits; the actor's mean and std are in these units

The constructor takes `residual: bool`: True means the action is tau_r and the env applies
tau_b + tau_r; False means the action is the full torque. The training wrappers add
`info["truncation"]`, the time limit and auto-reset; envs need not.

The biped env registers itself from `train/env.py` under the robot names:

  from train import envs
  envs.register("kangaroo", lambda **kw: BipedEnv("kangaroo", **kw))

`make` imports `train.env` the first time it meets an unknown name. Names "brax:<name>" wrap
`brax.envs.get_environment(<name>)` with `BraxEnv`.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Dict, Tuple

from train.envs.point_mass import PointMassOracle

_REGISTRY: Dict[str, Callable[..., Any]] = {}
_HOOK_MODULES = ("train.env",)
_hooks_loaded = False


_PPO_DEFAULTS: Dict[str, Dict[str, Any]] = {}


def register(name: str, factory: Callable[..., Any],
             ppo_defaults: Dict[str, Any] | None = None) -> None:
  """Registers `factory(**kwargs) -> env` under `name` (replacing any earlier one).

  `ppo_defaults` are `PPOConfig` overrides (dotted keys allowed) that suit this env, applied by
  `train.run` under the user's own flags (e.g. the episode length of a 10 s episode).
  """
  _REGISTRY[name] = factory
  _PPO_DEFAULTS[name] = dict(ppo_defaults or {})


def ppo_defaults(name: str) -> Dict[str, Any]:
  """The env's recommended `PPOConfig` overrides ({} for unknown names)."""
  _load_hooks()
  return dict(_PPO_DEFAULTS.get(name, {}))


def _load_hooks() -> list:
  """Imports the modules that register more envs; returns the import errors met."""
  global _hooks_loaded
  errors = []
  if not _hooks_loaded:
    for module in _HOOK_MODULES:
      try:
        importlib.import_module(module)
      except ModuleNotFoundError as e:
        if e.name != module:  # the module exists but one of its imports is missing
          errors.append(f"{module}: {e!r}")
          continue
      except Exception as e:  # pylint: disable=broad-except
        errors.append(f"{module}: {e!r}")
        continue
    _hooks_loaded = not errors
  return errors


def names() -> Tuple[str, ...]:
  """Registered env names (after trying the `train.env` hook)."""
  _load_hooks()
  return tuple(sorted(_REGISTRY))


def make(name: str, **kwargs: Any):
  """Builds env `name` with constructor `kwargs` (e.g. residual=True, beta=1.0)."""
  if name.startswith("brax:"):
    from train.envs.brax_adapter import BraxEnv  # pylint: disable=g-import-not-at-top
    kwargs.pop("residual", None)
    return BraxEnv.from_name(name[len("brax:"):], **kwargs)
  errors = [] if name in _REGISTRY else _load_hooks()
  if name not in _REGISTRY:
    msg = f"unknown env {name!r}; known envs: {sorted(_REGISTRY)} (and 'brax:<name>')"
    if errors:
      msg += "; registering hooks failed: " + "; ".join(errors)
    raise KeyError(msg)
  return _REGISTRY[name](**kwargs)


register("point_mass_oracle", PointMassOracle)
