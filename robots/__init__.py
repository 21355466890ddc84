"""The paper's three bipeds (Kangaroo, Unitree H1-2, Bruce) as MuJoCo models, plus a loader for
any other MJCF biped.

    >>> import robots
    >>> robots.names()
    ('bruce', 'h1_2', 'kangaroo')
    >>> r = robots.load("h1_2")
    >>> r.mj_model.nu, r.gait.step_duration
"""

from __future__ import annotations

import functools
import json
import os
from typing import Mapping

import mujoco

from robots import _biped, bruce, h1_2, kangaroo
from robots._biped import Terrain
from robots._robot import GaitParams, Robot, RobotError, RobotMetadata, SIDES, build_robot

__all__ = ["GaitParams", "Robot", "RobotError", "RobotMetadata", "Terrain", "from_mjcf", "load",
           "names"]

_AUTHORED = {"kangaroo": kangaroo, "h1_2": h1_2, "bruce": bruce}
_OPTIONAL = ("unitree_h1",)


def names() -> tuple[str, ...]:
  """Names accepted by `load` (the authored robots; `unitree_h1` needs the `menagerie` extra)."""
  return tuple(sorted(_AUTHORED)) + _OPTIONAL


def _authored_metadata(module) -> RobotMetadata:
  p = module.PARAMS
  return RobotMetadata(
      leg_joints={s: tuple(f"{s}_{l.name}" for l in p.legs) for s in SIDES},
      foot_sites={s: f"{s}_foot" for s in SIDES},
      contact_sites={s: tuple(_biped.contact_names(p, s)) for s in SIDES},
      contact_geoms={s: tuple(_biped.contact_names(p, s)) for s in SIDES},
      torso_body="torso", torso_site="torso", imu_site="imu",
      foot_type="line" if len(p.foot_y) == 1 else "flat",
      gait=module.GAIT,
  )


@functools.lru_cache(maxsize=None)
def _load_cached(name: str, terrain: Terrain) -> Robot:
  module = _AUTHORED[name]
  model = _biped.compile_model(module.PARAMS, terrain)
  return build_robot(name, model, _authored_metadata(module))


def load(name: str, terrain: Terrain = Terrain()) -> Robot:
  """Loads a robot by name.

  Args:
    name: one of `names()`.
    terrain: the floor: a plane (default) or a heightfield (`Terrain(kind="hfield", ...)`).

  Returns:
    A `Robot`. Its `mj_model` is shared between calls with the same arguments: copy it
    (`copy.copy(model)` is not enough; recompile or use `mujoco.MjModel` slicing) before writing
    to it.

  Raises:
    RobotError: unknown name (the message lists the known ones), or the optional model's package is
      missing.
  """
  if name in _AUTHORED:
    return _load_cached(name, terrain)
  if name == "unitree_h1":
    from robots import menagerie
    return menagerie.load_unitree_h1()
  raise RobotError(f"unknown robot {name!r}; known robots: {', '.join(names())}")


def from_mjcf(path: str | os.PathLike, metadata: RobotMetadata | Mapping | str | os.PathLike,
              name: str | None = None) -> Robot:
  """Loads any MJCF biped with a metadata description.

  Args:
    path: MJCF file; it must contain the floor, a free base, joint motors and a `home` keyframe
      (or whichever key `metadata.home_key` names).
    metadata: a `RobotMetadata`, a dict of its fields, or a JSON file holding that dict.
    name: robot name (default: the file's stem).

  Raises:
    RobotError: the metadata names a joint, site, body or key that the model lacks (the message
      says which), or is malformed.
  """
  if isinstance(metadata, (str, os.PathLike)):
    with open(metadata) as f:
      metadata = json.load(f)
  if not isinstance(metadata, RobotMetadata):
    metadata = RobotMetadata.from_dict(metadata)
  try:
    model = mujoco.MjModel.from_xml_path(os.fspath(path))
  except ValueError as e:
    raise RobotError(f"could not compile {path}: {e}") from e
  name = name or os.path.splitext(os.path.basename(os.fspath(path)))[0]
  return build_robot(name, model, metadata)
