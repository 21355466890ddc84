"""The paper's three bipeds (Kangaroo, Unitree H1-2, Bruce) as MuJoCo models, MuJoCo Menagerie's
Unitree H1, Booster T1 and Berkeley Humanoid (optional), and an importer for any MJCF biped.

    >>> import robots
    >>> robots.names()
    ('bruce', 'h1_2', 'kangaroo', 'berkeley_humanoid', 'booster_t1', 'unitree_h1')
    >>> r = robots.load("h1_2")
    >>> r.mj_model.nu, r.gait.step_duration
    >>> r = robots.import_mjcf("my_biped.xml")  # legs, feet, motors, contacts, home, gait found
"""

from __future__ import annotations

import functools
import json
import os
from typing import Mapping

import mujoco

from robots import _biped, bruce, h1_2, kangaroo, menagerie
from robots._biped import Terrain
from robots._import import derive_gait, import_mjcf
from robots._robot import (GaitParams, Robot, RobotError, RobotMetadata, SIDES, TIMESTEP,
                           build_robot)

__all__ = ["GaitParams", "Robot", "RobotError", "RobotMetadata", "TIMESTEP", "Terrain",
           "derive_gait", "from_mjcf", "import_mjcf", "load", "names"]

_AUTHORED = {"kangaroo": kangaroo, "h1_2": h1_2, "bruce": bruce}
_OPTIONAL = tuple(sorted(menagerie.SCENES))


def names() -> tuple[str, ...]:
  """Names accepted by `load`: the authored robots, then the Menagerie ones (`menagerie` extra)."""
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
  if name in _OPTIONAL:
    return menagerie.load(name, terrain)
  module = _AUTHORED[name]
  model = _biped.compile_model(module.PARAMS, terrain)
  return build_robot(name, model, _authored_metadata(module))


@functools.lru_cache(maxsize=8)
def _import_cached(path: str, mtime: float, terrain: Terrain) -> Robot:
  del mtime  # part of the cache key only: an edited file is imported again
  return import_mjcf(path, terrain=None if terrain == Terrain() else terrain)


def load(name: str, terrain: Terrain = Terrain()) -> Robot:
  """Loads a robot by name, or imports an MJCF file (`import_mjcf` with its defaults).

  Args:
    name: one of `names()`, or the path of an MJCF file (a name ending in ".xml").
    terrain: the floor: a plane (default: for a file, its own floor plane) or a heightfield
      (`Terrain(kind="hfield", ...)`).

  Returns:
    A `Robot`. Its `mj_model` is shared between calls with the same arguments: copy it
    (`copy.copy(model)` is not enough; recompile or use `mujoco.MjModel` slicing) before writing
    to it.

  Raises:
    RobotError: unknown name (the message lists the known ones), the optional model's package is
      missing, or the file cannot be imported (see `import_mjcf`).
  """
  if name in _AUTHORED or name in _OPTIONAL:
    if name in _OPTIONAL:
      menagerie.scene_path(name)  # a missing package is an error every time, never cached
    return _load_cached(name, terrain)
  if os.fspath(name).endswith(".xml"):
    path = os.path.abspath(os.fspath(name))
    if not os.path.isfile(path):
      raise RobotError(f"no MJCF file {name!r}")
    return _import_cached(path, os.path.getmtime(path), terrain)
  raise RobotError(f"unknown robot {name!r}; known robots: {', '.join(names())} (or an MJCF "
                   "file's path, ending in .xml)")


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
      says which), or is malformed, or the timestep is not `TIMESTEP`.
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
