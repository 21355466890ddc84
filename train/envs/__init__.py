"""Env registry: `train.envs.make(name, config, residual=...)`.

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

An env is built from its config (a frozen dataclass, `default_config(name)`; `train.config`
overrides it) and `residual: bool`: True means the action is tau_r and the env applies
tau_b + tau_r; False means the action is the full torque. The training wrappers add
`info["truncation"]`, the time limit and auto-reset; envs need not.

Registered: every robot of `robots.names()` (the paper's "kangaroo", "h1_2", "bruce" and the
imported Menagerie bipeds: `train.envs.biped.BipedEnv`), any MJCF biped by its file's path (a
name ending in ".xml", imported by `robots.import_mjcf`), the point-mass check
("point_mass_oracle"), and "brax:<name>" (`brax.envs.get_environment(<name>)` through `BraxEnv`,
which takes no config).
"""

from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

from train.envs.point_mass import PointMassConfig, PointMassOracle


class _Entry(NamedTuple):
  factory: Callable[..., Any]  # (config, residual) -> env
  config: Callable[[], Any]  # () -> the default config


_REGISTRY: Dict[str, _Entry] = {}
BIPEDS = ("kangaroo", "h1_2", "bruce")  # the paper's robots


def is_biped(name: str) -> bool:
  """A robot that `robots.load` knows by name, or an MJCF file's path (ending in ".xml")."""
  import robots  # pylint: disable=g-import-not-at-top
  return name in robots.names() or str(name).endswith(".xml")


def robot_name(name: str) -> str:
  """`name` as a config and an export record it: an MJCF path made absolute, a name as is."""
  import os  # pylint: disable=g-import-not-at-top
  return os.path.abspath(os.path.expanduser(name)) if str(name).endswith(".xml") else name


def register(name: str, factory: Callable[..., Any], default_config: Callable[[], Any]) -> None:
  """Registers `factory(config, residual) -> env` under `name`, with its default config."""
  _REGISTRY[name] = _Entry(factory, default_config)


def _biped(name: str) -> _Entry:
  def factory(config, residual):
    from train.envs import biped  # pylint: disable=g-import-not-at-top  (MJX, robots)
    return biped.BipedEnv(name, config, residual)

  def config():
    from train.envs import biped  # pylint: disable=g-import-not-at-top
    return biped.EnvConfig()

  return _Entry(factory, config)


def _check(name: str) -> None:
  if name in _REGISTRY or name.startswith("brax:"):
    return
  if str(name).endswith(".xml"):
    import os  # pylint: disable=g-import-not-at-top
    if not os.path.isfile(name):
      raise KeyError(f"no MJCF file {name!r}")
    return
  if not is_biped(name):
    raise KeyError(f"unknown env {name!r}; known envs: {list(names())} (an MJCF file's path, "
                   "ending in .xml, and 'brax:<name>')")


def _entry(name: str) -> _Entry:
  return _REGISTRY[name] if name in _REGISTRY else _biped(name)


def names() -> Tuple[str, ...]:
  """The registered envs and every robot of `robots.names()`."""
  import robots  # pylint: disable=g-import-not-at-top
  return tuple(sorted(set(_REGISTRY) | set(robots.names())))


def default_config(name: str) -> Optional[Any]:
  """The env's default config (None for an env that takes none).

  Raises:
    KeyError: unknown env name.
  """
  _check(name)
  return None if name.startswith("brax:") else _entry(name).config()


def make(name: str, config: Optional[Any] = None, residual: bool = True):
  """Builds env `name` from `config` (None: its default).

  Raises:
    KeyError: unknown env name.
  """
  _check(name)
  if name.startswith("brax:"):
    from train.envs.brax_adapter import BraxEnv  # pylint: disable=g-import-not-at-top
    if config is not None:
      raise ValueError(f"{name} takes no env config")
    return BraxEnv.from_name(name[len("brax:"):])
  entry = _entry(name)
  return entry.factory(entry.config() if config is None else config, residual)


register("point_mass_oracle", lambda config, residual: PointMassOracle(config, residual),
         PointMassConfig)
for _name in BIPEDS:
  _REGISTRY[_name] = _biped(_name)
