"""Orbax checkpoints of `TrainingState`, with the run's config as JSON beside each.

Layout: `DIR/checkpoints/<env_steps>/{state, config}` (an orbax `CheckpointManager` of
`Composite(state=StandardSave, config=JsonSave)`). `restore_intact` falls back from a damaged
newest checkpoint to the newest one that reads, and moves the damaged ones to
`DIR/checkpoints.damaged/`; each saved step holds a manifest of its files' SHA-256 (`verify`), so
that damage is found before orbax reads the files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from typing import Any, Dict, List, Optional, Tuple

import jax
import orbax.checkpoint as ocp

_LOG = logging.getLogger(__name__)


def _manager(directory: str, max_to_keep: Optional[int] = 3) -> ocp.CheckpointManager:
  options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
  return ocp.CheckpointManager(os.path.abspath(os.path.join(directory, "checkpoints")),
                               options=options)


def save(directory: str, training_state: Any, config: Dict[str, Any],
         max_to_keep: Optional[int] = 3) -> int:
  """Saves the state under step = its `env_steps`; returns that step. Blocks until written."""
  step = int(jax.device_get(training_state.env_steps))
  with _manager(directory, max_to_keep) as mngr:
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(training_state),
                                            config=ocp.args.JsonSave(config)), force=True)
    mngr.wait_until_finished()
  if jax.process_count() == 1:  # one writer sees every file of the step
    path = _step_dir(directory, step)
    digest = _digest(path)
    # Written whole or not at all: a kill mid-write must not leave a truncated manifest.
    tmp = os.path.join(path, MANIFEST + ".tmp")
    with open(tmp, "w") as f:
      json.dump(digest, f)
    os.replace(tmp, os.path.join(path, MANIFEST))
  return step


# Written beside a saved step's files: their sizes and SHA-256, so that a damaged checkpoint is
# told apart before orbax reads it.
MANIFEST = "files.sha256.json"


def _step_dir(directory: str, step: int) -> str:
  return os.path.join(os.path.abspath(directory), "checkpoints", str(step))


def _digest(path: str) -> Dict[str, List[Any]]:
  out = {}
  for root, _, files in os.walk(path):
    for name in files:
      full = os.path.join(root, name)
      rel = os.path.relpath(full, path)
      if rel == MANIFEST:
        continue
      h = hashlib.sha256()
      with open(full, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
          h.update(block)
      out[rel] = [os.path.getsize(full), h.hexdigest()]
  return out


def verify(directory: str, step: int) -> Optional[str]:
  """Why checkpoint `step` is damaged (a file missing, resized or changed since it was saved),
  or None when its files match their manifest (or it has none, e.g. a multi-host save)."""
  path = _step_dir(directory, step)
  try:
    with open(os.path.join(path, MANIFEST)) as f:
      expected = json.load(f)
  except FileNotFoundError:
    return None
  except (OSError, ValueError):
    return f"its {MANIFEST} does not read"
  found = _digest(path)
  for rel, (size, sha) in sorted(expected.items()):
    if rel not in found:
      return f"{rel} is missing"
    if found[rel][0] != size:
      return f"{rel} has {found[rel][0]} bytes, {size} when saved"
    if found[rel][1] != sha:
      return f"{rel} changed since it was saved"
  return None


def latest_step(directory: str) -> Optional[int]:
  """The newest checkpoint step under `directory/checkpoints`, or None."""
  if not os.path.isdir(os.path.join(directory, "checkpoints")):
    return None
  with _manager(directory, None) as mngr:
    return mngr.latest_step()


def restore(directory: str, target: Any, step: Optional[int] = None) -> Tuple[Any, Dict[str, Any]]:
  """Restores `(training_state, config)`; `target` is a `TrainingState` giving the structure
  (e.g. a fresh `ppo.init`). `step` defaults to the latest."""
  with _manager(directory, None) as mngr:
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {directory}/checkpoints")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                     config=ocp.args.JsonRestore()))
  return out.state, dict(out.config)


def steps(directory: str) -> List[int]:
  """The checkpoint steps under `directory/checkpoints`, oldest first.

  Read from the folder names (orbax renames a step's folder to its number once the step is
  written), not through a `CheckpointManager`, whose creation synchronizes all processes: any
  one process may call this.
  """
  root = os.path.join(directory, "checkpoints")
  if not os.path.isdir(root):
    return []
  return sorted(int(n) for n in os.listdir(root)
                if n.isdigit() and os.path.isdir(os.path.join(root, n)))


class CheckpointError(RuntimeError):
  """No checkpoint of a run can be restored."""


def _first_line(e: BaseException) -> str:
  text = str(e).strip().splitlines()
  return f"{type(e).__name__}: {text[0] if text else ''}"[:300]


def restore_intact(directory: str, target: Any) -> Tuple[Any, Dict[str, Any], int]:
  """Restores the newest checkpoint that reads: `(training_state, config, step)`.

  A newer checkpoint that fails to restore while an older one restores is damaged (e.g. a
  write cut short): it is moved to `directory/checkpoints.damaged/<step>` with a warning, so
  that training can write that step again.

  Raises:
    CheckpointError: no checkpoint restores (the message names the newest one's error).
  """
  found = steps(directory)
  if not found:
    raise CheckpointError(f"no checkpoint under {directory}/checkpoints")
  failed = []
  for step in reversed(found):
    why = verify(directory, step)
    if why is not None:
      failed.append((step, why))
      continue
    try:
      state, config = restore(directory, target, step)
    except Exception as e:  # pylint: disable=broad-except  (orbax raises many kinds)
      failed.append((step, _first_line(e)))
      continue
    for bad, why in failed:
      dest = os.path.join(directory, "checkpoints.damaged", str(bad))
      shutil.rmtree(dest, ignore_errors=True)
      os.makedirs(os.path.dirname(dest), exist_ok=True)
      shutil.move(os.path.join(directory, "checkpoints", str(bad)), dest)
      _LOG.warning("checkpoint %d is damaged (%s): moved it to %s; resuming from %d",
                   bad, why, dest, step)
    return state, config, step
  step, why = failed[0]
  raise CheckpointError(f"no checkpoint under {directory}/checkpoints restores; the newest "
                        f"({step}): {why}")
