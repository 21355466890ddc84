"""Exported policies: the actor and its normalizer, for deployment without the training code.

`export_policy` writes `params.msgpack` (flax.serialization) and `config.json`; `load_exported`
rebuilds the deterministic policy from them with flax and jax alone. An export also records the
env settings that shape the base and oracle torques, which a trained residual policy is tied to
(`POLICY_SETTINGS`: `policy_settings` reads them off an env, `export_settings` gives the env
config that reproduces them).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable, Dict, NamedTuple, Tuple

from flax import serialization
import jax
import jax.numpy as jnp
import numpy as np

from train import networks as networks_lib

EXPORT_FORMAT = "train.networks/v1"
EXPORT_FILES = ("config.json", "params.msgpack")  # what `export_policy` writes

# The env settings that shape the base and oracle torques. Exports written before these were
# recorded ran with the values of `LEGACY_POLICY_SETTINGS`.
POLICY_SETTINGS = ("contact_model", "qp_iterations", "wbc_overrides")
LEGACY_POLICY_SETTINGS = {"contact_model": "points", "qp_iterations": 20}


def policy_settings(env: Any) -> Dict[str, Any]:
  """The resolved `POLICY_SETTINGS` of `env` (what its WBC actually runs with); {} for an env
  without the model-based controller."""
  w = getattr(env, "walker", None)
  if w is None:
    return {}
  out = {"contact_model": str(w.wbc_cfg.contact_model), "qp_iterations": int(w.wbc_cfg.iterations)}
  if env.config.wbc_overrides:  # recorded only when set, so older exports read the same
    out["wbc_overrides"] = [list(p) for p in env.config.wbc_overrides]
  return out


def export_settings(config: Dict[str, Any]) -> Dict[str, Any]:
  """`EnvConfig` fields that reproduce the env an export was trained in.

  Args:
    config: an export's config.json (`export_policy`).

  Raises:
    ValueError: its "env" entry is not a mapping of `POLICY_SETTINGS`.
  """
  settings = config.get("env")
  if settings is None:
    return dict(LEGACY_POLICY_SETTINGS)
  if not isinstance(settings, dict) or set(settings) - set(POLICY_SETTINGS):
    raise ValueError(f"the export's env settings {settings!r} are not a mapping of "
                     f"{POLICY_SETTINGS}")
  out = dict(settings)
  if "wbc_overrides" in out:
    out["wbc_overrides"] = tuple(tuple(p) for p in out["wbc_overrides"])
  return out


def export_policy(directory: str, networks: networks_lib.PPONetworks, policy_params: Any,
                  state_statistics: networks_lib.RunningStatistics,
                  normalize_observations: bool = True,
                  extra_config: Dict[str, Any] | None = None) -> None:
  """Writes `directory/params.msgpack` and `directory/config.json`.

  params.msgpack (flax.serialization) holds `{"policy": actor params, "obs_mean": (obs_size,),
  "obs_std": (obs_size,)}`; config.json holds the network config, sizes and action scale, enough
  for `load_exported` to rebuild the deterministic policy.
  """
  os.makedirs(directory, exist_ok=True)
  n = networks.observation_size["state"][-1]
  if normalize_observations:
    mean, std = np.asarray(state_statistics.mean), np.asarray(state_statistics.std)
  else:
    mean, std = np.zeros((n,), np.float32), np.ones((n,), np.float32)
  blob = {"policy": jax.device_get(policy_params), "obs_mean": mean, "obs_std": std}
  with open(os.path.join(directory, "params.msgpack"), "wb") as f:
    f.write(serialization.to_bytes(blob))
  config = {
      "format": EXPORT_FORMAT,
      "network": dataclasses.asdict(networks.config),
      "observation_size": n,
      "action_size": networks.action_size,
      "action_scale": list(networks.actor.action_scale),
      **(extra_config or {}),
  }
  with open(os.path.join(directory, "config.json"), "w") as f:
    json.dump(config, f, indent=2)


def find_export(path: str) -> str:
  """The export folder that `path` names: `path` itself when it holds an export (the files of
  `EXPORT_FILES`), else its `export/` (a `train.run` output folder, whose own config.json is the
  run's configuration, not an export's).

  Raises:
    FileNotFoundError: neither holds an export (the message names what it looked for).
  """
  candidates = (path, os.path.join(path, "export"))
  for d in candidates:
    if all(os.path.isfile(os.path.join(d, f)) for f in EXPORT_FILES):
      return d
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{path!r} is not a directory")
  where = " and in ".join(map(repr, candidates))
  raise FileNotFoundError(f"no exported policy in {path!r}: looked for "
                          f"{' and '.join(EXPORT_FILES)} in {where} "
                          "(train.run writes them to DIR/export/)")


class ExportedPolicy(NamedTuple):
  """A deterministic policy rebuilt from an export.

  Attributes:
    policy_fn: `(carry, obs (..., obs_size)) -> (carry, action_mean (..., nu))`, jitted; obs is
      the raw (unnormalized) actor observation, or a dict with key "state".
    init_carry: `(batch_shape=()) -> carry` of zeros, to call at each episode start.
    config: the export's config.json.
  """
  policy_fn: Callable[[Any, Any], Tuple[Any, jax.Array]]
  init_carry: Callable[..., Any]
  config: Dict[str, Any]


def load_exported(directory: str) -> ExportedPolicy:
  """Loads `export_policy`'s output (needs only flax and jax)."""
  with open(os.path.join(directory, "config.json")) as f:
    config = json.load(f)
  with open(os.path.join(directory, "params.msgpack"), "rb") as f:
    blob = serialization.msgpack_restore(f.read())
  net_cfg = networks_lib.network_config_from_dict(config["network"])
  actor = networks_lib.Actor(int(config["action_size"]), tuple(config["action_scale"]), net_cfg)
  params = jax.tree.map(jnp.asarray, blob["policy"])
  stats = networks_lib.RunningStatistics(count=jnp.ones(()), mean=jnp.asarray(blob["obs_mean"]),
                            summed_variance=jnp.zeros_like(blob["obs_std"]),
                            std=jnp.asarray(blob["obs_std"]))

  @jax.jit
  def policy_fn(carry, obs):
    if isinstance(obs, dict):
      obs = obs["state"]
    obs = networks_lib.normalize(stats, obs, net_cfg.obs_clip)
    carry, mean, _ = actor.apply(params, carry, obs)
    return carry, mean

  def init(batch_shape: Tuple[int, ...] = ()) -> Any:
    return networks_lib.init_carry(net_cfg, tuple(batch_shape))

  return ExportedPolicy(policy_fn, init, config)
