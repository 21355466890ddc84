"""Exported policies: the actor and its normalizer, for deployment without the training code.

`export_policy` writes `params.msgpack` (flax.serialization) and `config.json`; `load_exported`
rebuilds the deterministic policy from them with flax and jax alone. An export also records the
env settings that shape the base and oracle torques, which a trained residual policy is tied to
(`POLICY_SETTINGS`: `policy_settings` reads them off an env, `export_settings` gives the env
config that reproduces them).

For deployment outside JAX, an export converts to ONNX (one control step, the LSTM carry as
explicit inputs and outputs, the whole config.json in the model's metadata; `onnx_model`), and
`load_onnx` runs that file with onnxruntime:

    python -m train.export RUN_DIR --onnx policy.onnx

RUN_DIR is a `train.run` output folder or its `export/`. The conversion needs jax2onnx and onnx,
running the file needs onnxruntime; the rest of this module needs flax and jax alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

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
    network_config: the actor's `networks.NetworkConfig` (None for an ONNX file).
    params: `(actor params, {"state": normalizer})` as `evaluator.actor_policy` takes them, so
      that an evaluation can pass them as an argument instead of compiling them in (None for an
      ONNX file).
  """
  policy_fn: Callable[[Any, Any], Tuple[Any, jax.Array]]
  init_carry: Callable[..., Any]
  config: Dict[str, Any]
  network_config: Optional[networks_lib.NetworkConfig] = None
  params: Any = None


class _Restored(NamedTuple):
  """An export's pieces: its config.json, network config, actor, actor params and statistics."""
  config: Dict[str, Any]
  net_cfg: networks_lib.NetworkConfig
  actor: networks_lib.Actor
  params: Any
  stats: networks_lib.RunningStatistics


def _restore(directory: str) -> _Restored:
  """Reads `export_policy`'s files in `directory`."""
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
  return _Restored(config, net_cfg, actor, params, stats)


def load_exported(directory: str) -> ExportedPolicy:
  """Loads `export_policy`'s output (needs only flax and jax)."""
  config, net_cfg, actor, params, stats = _restore(directory)

  @jax.jit
  def policy_fn(carry, obs):
    if isinstance(obs, dict):
      obs = obs["state"]
    obs = networks_lib.normalize(stats, obs, net_cfg.obs_clip)
    carry, mean, _ = actor.apply(params, carry, obs)
    return carry, mean

  def init(batch_shape: Tuple[int, ...] = ()) -> Any:
    return networks_lib.init_carry(net_cfg, tuple(batch_shape))

  return ExportedPolicy(policy_fn, init, config, net_cfg, (params, {"state": stats}))


# ---------------------------------------------------------------------------------------------
# ONNX.

ONNX_FORMAT = "train.export.onnx/v1"
ONNX_OPSET = 17
ONNX_INPUTS = ("obs", "h_in", "c_in")  # the carry inputs only for an LSTM actor
ONNX_OUTPUTS = ("action", "h_out", "c_out")
ONNX_NEEDS = "pip install jax2onnx onnx"


def onnx_model(directory: str, opset: int = ONNX_OPSET) -> Any:
  """One control step of an export's deterministic policy as an ONNX model (jax2onnx).

  Inputs, float32, with a dynamic batch dimension:
    obs: (batch, obs_size), the raw actor observation (obs["state"]); the export's normalization
      ((obs - obs_mean) / obs_std, clipped to ±obs_clip) is part of the graph.
    h_in, c_in: (num_layers, batch, hidden), each LSTM layer's hidden and cell state, zeros at an
      episode start; hidden is max(lstm_sizes), and a layer narrower than that uses its first
      lstm_sizes[i] entries (the others come out zero).
  Outputs: action (batch, action_size), the mean torque in N·m (τ_r for a residual policy, else
  τ), and h_out, c_out, the carry for the next step. An MLP actor has no carry: obs -> action.

  The metadata (`metadata_props`) holds "format" (`ONNX_FORMAT`), "export_config" (the whole
  config.json, as JSON), "robot", "observation_size", "action_size", "action_scale",
  "residual", "lstm_sizes" and "obs_clip" (lists and booleans as JSON).

  Args:
    directory: an export folder (`find_export`).
    opset: the ONNX opset to target.

  Returns:
    The `onnx.ModelProto`.

  Raises:
    ImportError: jax2onnx or onnx is not installed (the message says how to install them).
  """
  try:
    import jax2onnx  # pylint: disable=g-import-not-at-top
    import onnx  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ImportError(f"ONNX export needs jax2onnx and onnx ({ONNX_NEEDS}): {e}") from None
  config, net_cfg, actor, params, stats = _restore(directory)
  n, nu = int(config["observation_size"]), int(config["action_size"])
  sizes = tuple(net_cfg.lstm_sizes) if net_cfg.policy == "lstm" else ()
  width = max(sizes, default=0)

  def step(obs, *carry):
    obs = networks_lib.normalize(stats, obs, net_cfg.obs_clip)
    if not sizes:
      return actor.apply(params, (), obs)[1]
    h, c = carry
    lstm = tuple((c[i, :, :s], h[i, :, :s]) for i, s in enumerate(sizes))  # flax's (c, h)
    lstm, action, _ = actor.apply(params, lstm, obs)
    pad = lambda x: jnp.pad(x, ((0, 0), (0, width - x.shape[-1])))
    return (action, jnp.stack([pad(h) for _, h in lstm]), jnp.stack([pad(c) for c, _ in lstm]))

  specs = [("batch", n)] + [(len(sizes), "batch", width)] * (2 if sizes else 0)
  model = jax2onnx.to_onnx(step, specs, model_name="policy", opset=opset,
                           input_names=list(ONNX_INPUTS[:len(specs)]),
                           output_names=list(ONNX_OUTPUTS[:len(specs)]))
  carry_in, carry_out = ((", h_in, c_in (num_layers, batch, hidden)", ", h_out, c_out") if sizes
                         else ("", ""))
  model.doc_string = (f"One control step of the deterministic policy: obs (batch, obs_size), the "
                      f"raw observation{carry_in} -> action (batch, action_size) in N·m"
                      f"{carry_out}. The metadata's export_config is the export's config.json.")
  onnx.helper.set_model_props(model, {
      "format": ONNX_FORMAT,
      "export_config": json.dumps(config),
      "robot": str(config.get("robot", "")),
      "observation_size": str(n),
      "action_size": str(nu),
      "action_scale": json.dumps(list(config["action_scale"])),
      "residual": json.dumps(bool(config.get("residual", True))),
      "lstm_sizes": json.dumps(list(sizes)),
      "obs_clip": repr(float(net_cfg.obs_clip)),
  })
  _drop_unused_initializers(model.graph)
  onnx.checker.check_model(model)
  return model


def _drop_unused_initializers(graph: Any) -> None:
  """Removes the constants that no node reads (onnxruntime warns of each at load)."""
  used = {o.name for o in graph.output}
  stack = [graph]
  while stack:
    for node in stack.pop().node:
      used.update(node.input)
      for a in node.attribute:  # the bodies of control flow
        stack.extend([a.g] if a.HasField("g") else [])
        stack.extend(a.graphs)
  keep = [t for t in graph.initializer if t.name in used]
  del graph.initializer[:]
  graph.initializer.extend(keep)


def export_onnx(directory: str, path: str, opset: int = ONNX_OPSET) -> None:
  """Writes `onnx_model(directory, opset)` to the file `path` (one self-contained file)."""
  import onnx  # pylint: disable=g-import-not-at-top
  model = onnx_model(directory, opset)
  onnx.save(model, path)


def load_onnx(path: str) -> ExportedPolicy:
  """Loads `export_onnx`'s output with onnxruntime, as `load_exported` loads an export.

  `policy_fn(carry, obs (..., obs_size))` returns numpy arrays; the carry is the tuple of the
  model's carry tensors, `(h, c)`, each (num_layers, batch, hidden) with batch the product of
  the `init_carry` batch shape (1 for one unbatched observation); () for an MLP actor.

  Raises:
    ImportError: onnxruntime is not installed.
    ValueError: the file is not an ONNX model of `export_onnx`.
  """
  try:
    import onnxruntime  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ImportError(f"running an ONNX policy needs onnxruntime (pip install onnxruntime): "
                      f"{e}") from None
  runtime = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
  meta = runtime.get_modelmeta().custom_metadata_map
  if meta.get("format") != ONNX_FORMAT or "export_config" not in meta:
    raise ValueError(f"{path!r} is not an ONNX policy of train.export (its metadata has no "
                     f"format {ONNX_FORMAT!r} and export_config)")
  config = json.loads(meta["export_config"])
  n, nu = int(config["observation_size"]), int(config["action_size"])
  carry_in = [i for i in runtime.get_inputs() if i.name != ONNX_INPUTS[0]]
  carry_out = [o.name for o in runtime.get_outputs() if o.name != ONNX_OUTPUTS[0]]

  def policy_fn(carry, obs):
    if isinstance(obs, dict):
      obs = obs["state"]
    obs = np.asarray(obs, np.float32)
    feed = {ONNX_INPUTS[0]: obs.reshape(-1, n), **{i.name: c for i, c in zip(carry_in, carry)}}
    action, *carry = runtime.run([ONNX_OUTPUTS[0], *carry_out], feed)
    return tuple(carry), action.reshape(obs.shape[:-1] + (nu,))

  def init(batch_shape: Tuple[int, ...] = ()) -> Any:
    batch = int(np.prod(batch_shape, dtype=np.int64))
    return tuple(np.zeros((i.shape[0], batch, i.shape[2]), np.float32) for i in carry_in)

  return ExportedPolicy(policy_fn, init, config)


def main(argv=None) -> int:
  """`python -m train.export RUN_DIR --onnx OUT.onnx`: an export as an ONNX model."""
  ap = argparse.ArgumentParser(
      prog="python -m train.export",
      description="Convert an exported policy to ONNX (one control step, the LSTM carry as "
                  "explicit inputs and outputs; see train.export.onnx_model).")
  ap.add_argument("run_dir", metavar="RUN_DIR", help="a train.run output folder or its export/")
  ap.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
  ap.add_argument("--opset", type=int, default=ONNX_OPSET, help="ONNX opset (default: %(default)s)")
  args = ap.parse_args(argv)
  out = args.onnx
  try:
    directory = find_export(args.run_dir)
  except FileNotFoundError as e:
    raise SystemExit(f"error: {e}") from None
  if not out.endswith(".onnx"):
    raise SystemExit(f"error: --onnx {out!r}: the file name must end in .onnx")
  parent = os.path.dirname(os.path.abspath(out))
  if os.path.isdir(out):
    raise SystemExit(f"error: --onnx {out!r} is a directory")
  if not os.path.isdir(parent):
    raise SystemExit(f"error: --onnx {out!r}: no directory {parent!r}")
  if not os.access(parent, os.W_OK) or (os.path.exists(out) and not os.access(out, os.W_OK)):
    raise SystemExit(f"error: --onnx {out!r}: not writable")
  try:
    model = onnx_model(directory, args.opset)
  except ImportError:
    raise SystemExit(f"error: --onnx needs jax2onnx and onnx ({ONNX_NEEDS})") from None
  except Exception as e:  # corrupt files, params that don't fit the network, an op not converted
    raise SystemExit(f"error: cannot convert the exported policy in {directory}: "
                     f"{type(e).__name__}: {_first_line(e)}") from None
  import onnx  # pylint: disable=g-import-not-at-top
  try:
    onnx.save(model, out)
  except OSError as e:
    raise SystemExit(f"error: --onnx {out!r}: cannot write it: {e.strerror or e}") from None
  meta = {p.key: p.value for p in model.metadata_props}
  carry = (f", LSTM {meta['lstm_sizes']} carry h_in, c_in -> h_out, c_out"
           if json.loads(meta["lstm_sizes"]) else "")
  print(f"wrote {out}: {meta['robot'] or 'policy'}, obs ({meta['observation_size']}) -> action "
        f"({meta['action_size']}){carry}")
  return 0


def _first_line(e: Exception) -> str:
  lines = str(e).strip().splitlines()
  return lines[0] if lines else ""


if __name__ == "__main__":
  sys.exit(main())
