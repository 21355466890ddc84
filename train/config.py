"""One configuration system: typed frozen dataclasses and one dotted override path.

Every configuration of a run is a frozen dataclass: `train.ppo.PPOConfig` holds the network's
`NetworkConfig` and the env's own config (`train.envs.biped.EnvConfig` for the bipeds, which holds
the rewards, the randomization and the planner's and WBC's overrides). `override` reaches any field
of that tree by its dotted path, as `--set a.b=c` does on the command line:

    override(cfg, {"learning_rate": "1e-3", "network.lstm_sizes": "64,64", "env.beta": 0.5,
                   "env.wbc_overrides.k_xi": "1", "env.rewards.dcm": "20,10"})

String values are parsed to the field's type; JSON values (lists, mappings) are accepted as they
come from a saved config.json. An unknown key, a value of the wrong type or a value the dataclass
rejects raises `ConfigError` with a one-line message naming the key, before anything compiles.

Two kinds of field are special, through their `dataclasses.field(metadata=...)`:
  - {"keys": names}: a table of (name, value) overrides of a config that is only built later
    (the WBC's and the planner's, which depend on the robot); `a.table.name=value` sets one entry.
  - {"derived": {"sub": "field"}}: a nested config whose `sub` follows the outer `field` (e.g. the
    randomization's beta follows the env's); setting it directly is refused with a pointer.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any, Dict, Mapping, Sequence, Tuple


class ConfigError(ValueError):
  """A configuration key or value that the configuration cannot take."""


def pairs(value: Any, keys: Sequence[str], what: str) -> Tuple[Tuple[str, Any], ...]:
  """A table of (name, value) overrides as a sorted, hashable tuple.

  Accepts a mapping or a sequence of pairs (a JSON list of lists, as a saved config holds it).
  Values are finite numbers >= 0 (or tuples of them).

  Raises:
    ConfigError: a name outside `keys`, a repeated name, or a value that is not such a number.
  """
  if isinstance(value, Mapping):
    items = list(value.items())
  elif isinstance(value, (list, tuple)):
    items = list(value)
  else:
    raise ConfigError(f"{what} must be (name, value) pairs, got {value!r}")
  out: Dict[str, Any] = {}
  for item in items:
    if not isinstance(item, (list, tuple)) or len(item) != 2:
      raise ConfigError(f"{what} must hold (name, value) pairs, got {item!r}")
    name, raw = item
    if name not in keys:
      raise ConfigError(f"{what}: {name!r} is not one of {tuple(keys)}")
    if name in out:
      raise ConfigError(f"{what}: {name!r} is given twice")
    out[str(name)] = _number(raw, f"{what}.{name}")
  return tuple(sorted(out.items()))


def _number(raw: Any, key: str):
  """A finite number >= 0, or a tuple of them, from a number, a string or a list."""
  if isinstance(raw, str):
    text = raw.strip().strip("()[] ")
    raw = [x for x in text.split(",")] if "," in text else text
  if isinstance(raw, (list, tuple)):
    return tuple(_number(x, key) for x in raw)
  try:
    value = float(raw)
  except (TypeError, ValueError):
    value = float("nan")
  if isinstance(raw, bool) or not (math.isfinite(value) and value >= 0):
    raise ConfigError(f"{key} must be a finite number >= 0, got {raw!r}")
  return value


def override(cfg: Any, overrides: Mapping[str, Any]) -> Any:
  """`cfg` (a frozen dataclass) with `overrides` (dotted key -> value) applied.

  Raises:
    ConfigError: see the module docstring.
  """
  for key, value in overrides.items():
    cfg = _set(cfg, key.split("."), value, key)
  validate(cfg)
  return cfg


def validate(cfg: Any) -> None:
  """Runs the `validate()` method (checks between fields) of every dataclass in the tree.

  Raises:
    ConfigError: one of them fails.
  """
  if not dataclasses.is_dataclass(cfg):
    return
  for f in dataclasses.fields(cfg):
    validate(getattr(cfg, f.name))
  check = getattr(cfg, "validate", None)
  if callable(check):
    try:
      check()
    except ConfigError:
      raise
    except (TypeError, ValueError) as e:
      raise ConfigError(str(e)) from None


def _set(cfg: Any, path: Sequence[str], value: Any, key: str) -> Any:
  if not dataclasses.is_dataclass(cfg):
    raise ConfigError(f"{key}: {'.'.join(path)} is not a configuration field here")
  fields = {f.name: f for f in dataclasses.fields(cfg)}
  name, rest = path[0], path[1:]
  if name not in fields:
    raise ConfigError(f"unknown config key {key!r}: {type(cfg).__name__} has no field {name!r} "
                      f"(fields: {', '.join(sorted(fields))})")
  field = fields[name]
  current = getattr(cfg, name)
  parts = key.split(".")
  outer = parts[:len(parts) - len(path)]  # the dotted path of `cfg` itself
  here = ".".join(outer + [name])
  if "keys" in field.metadata:
    table = dict(current)
    if rest:
      if len(rest) != 1:
        raise ConfigError(f"{key}: {name} takes one name after it")
      table[rest[0]] = value
    else:
      table = parse_pairs(value, key) if isinstance(value, str) else value
    new = pairs(table, field.metadata["keys"], here)
  elif rest:
    derived = field.metadata.get("derived", {})
    if rest[0] in derived and len(rest) == 1:
      raise ConfigError(f"{key} follows {'.'.join(outer + [derived[rest[0]]])}; set that instead")
    new = _set(current, rest, value, key)
  else:
    hint = typing.get_type_hints(type(cfg)).get(name, Any)
    new = coerce(value, hint, current, key)
  try:
    return dataclasses.replace(cfg, **{name: new})
  except ConfigError:
    raise
  except (TypeError, ValueError) as e:
    raise ConfigError(f"{key}={value!r}: {e}") from None


def parse_pairs(text: str, key: str, sep: str = ";") -> list:
  """"name=value<sep>name=value" as [(name, value), ...] (a JSON mapping or list also works).

  Raises:
    ConfigError: an item is not name=value, or the JSON does not parse.
  """
  text = text.strip()
  if text.startswith("{") or text.startswith("["):
    return _json(text, key)
  out = []
  for item in (t for t in text.split(sep) if t.strip()):
    n, eq, v = item.partition("=")
    if not eq:
      raise ConfigError(f"{key}: expected name=value pairs, got {item!r}")
    out.append((n.strip(), v))
  return out


def coerce(value: Any, hint: Any, current: Any, key: str) -> Any:
  """`value` (a string from the command line, or a JSON value) as type `hint`.

  Raises:
    ConfigError: the value does not parse as that type.
  """
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if origin is typing.Union:  # Optional[X]
    if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
      return None
    inner = [a for a in args if a is not type(None)]
    return coerce(value, inner[0] if len(inner) == 1 else Any, current, key)
  if hint is Any or hint is None:
    hint = type(current) if current is not None else Any
    if hint is Any:
      return _json(value, key) if isinstance(value, str) else value
  if dataclasses.is_dataclass(hint) or dataclasses.is_dataclass(current):
    mapping = _json(value, key) if isinstance(value, str) else value
    if not isinstance(mapping, Mapping):
      raise ConfigError(f"{key}: expected a mapping of fields, got {value!r}")
    return from_dict(current, mapping, prefix=key + ".")
  if hint is bool:
    if isinstance(value, bool):
      return value
    text = str(value).strip().lower()
    if text not in ("true", "false", "1", "0"):
      raise ConfigError(f"{key}: expected true or false, got {value!r}")
    return text in ("true", "1")
  if hint is int:
    try:
      number = float(value)
    except (TypeError, ValueError):
      raise ConfigError(f"{key}: expected an integer, got {value!r}") from None
    if isinstance(value, bool) or not number.is_integer():
      raise ConfigError(f"{key}: expected an integer, got {value!r}")
    return int(number)
  if hint is float:
    try:
      if isinstance(value, bool):
        raise ValueError
      return float(value)
    except (TypeError, ValueError):
      raise ConfigError(f"{key}: expected a number, got {value!r}") from None
  if hint is str:
    if not isinstance(value, str):
      raise ConfigError(f"{key}: expected a string, got {value!r}")
    return value
  if hint is tuple or origin is tuple:
    if isinstance(value, str):
      text = value.strip().strip("()[] ")
      items = [x.strip() for x in text.split(",") if x.strip()]
    elif isinstance(value, (list, tuple)):
      items = list(value)
    else:
      raise ConfigError(f"{key}: expected a comma-separated list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
      kinds = [args[0]] * len(items)
    elif args:
      kinds = list(args)
    elif current and len(current) == len(items):  # bare `tuple`: the kinds of the current value
      kinds = [type(x) for x in current]
    else:
      kinds = [Any] * len(items)
    if len(kinds) != len(items):
      raise ConfigError(f"{key}: expected {len(kinds)} values, got {value!r}")
    return tuple(_auto(x, key) if k is Any else coerce(x, k, None, key)
                 for x, k in zip(items, kinds))
  if origin in (dict, Mapping) or hint in (dict, Mapping) or origin is typing.Mapping:
    mapping = _json(value, key) if isinstance(value, str) else value
    if not isinstance(mapping, Mapping):
      raise ConfigError(f"{key}: expected a mapping, got {value!r}")
    return dict(mapping)
  return value


def _auto(x: Any, key: str) -> Any:
  """A number from a string: an int if it reads as one, else a float."""
  if not isinstance(x, str):
    return x
  try:
    return int(x)
  except ValueError:
    return coerce(x, float, None, key)


def _json(text: str, key: str) -> Any:
  try:
    return json.loads(text)
  except ValueError:
    raise ConfigError(f"{key}: {text!r} is not JSON") from None


def to_dict(cfg: Any) -> Dict[str, Any]:
  """A JSON-ready dict of a config tree (tuples become lists)."""
  return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(base: Any, d: Mapping[str, Any], prefix: str = "") -> Any:
  """`base` with every entry of the nested mapping `d` (as `to_dict` writes it) set.

  Raises:
    ConfigError: an unknown key or a bad value, named with its dotted path.
  """
  flat: Dict[str, Any] = {}

  def walk(cfg, mapping, path):
    fields = {f.name: f for f in dataclasses.fields(cfg)} if dataclasses.is_dataclass(cfg) else {}
    for k, v in mapping.items():
      f = fields.get(k)
      sub = getattr(cfg, k, None) if f is not None else None
      if (f is not None and isinstance(v, Mapping) and dataclasses.is_dataclass(sub)):
        derived = f.metadata.get("derived", {})
        walk(sub, {kk: vv for kk, vv in v.items() if kk not in derived}, path + [k])
      else:
        flat[".".join(path + [k])] = v

  walk(base, d, [])
  try:
    return override(base, flat)
  except ConfigError as e:
    raise ConfigError(f"{prefix}{e}" if prefix and not str(e).startswith(prefix) else str(e)) \
        from None
