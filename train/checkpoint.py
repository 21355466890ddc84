"""Orbax checkpoints of `TrainingState`, with the run's config as JSON beside each.

Layout: `DIR/checkpoints/<env_steps>/{state, config}` (an orbax `CheckpointManager` of
`Composite(state=StandardSave, config=JsonSave)`).
"""

from __future__ import annotations

import os
from typing import Any, Dict, Optional, Tuple

import jax
import orbax.checkpoint as ocp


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
  return step


def latest_step(directory: str) -> Optional[int]:
  """The newest checkpoint step under `directory/checkpoints`, or None."""
  if not os.path.isdir(os.path.join(directory, "checkpoints")):
    return None
  with _manager(directory) as mngr:
    return mngr.latest_step()


def restore(directory: str, target: Any, step: Optional[int] = None) -> Tuple[Any, Dict[str, Any]]:
  """Restores `(training_state, config)`; `target` is a `TrainingState` giving the structure
  (e.g. a fresh `ppo.init`). `step` defaults to the latest."""
  with _manager(directory) as mngr:
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {directory}/checkpoints")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                     config=ocp.args.JsonRestore()))
  return out.state, dict(out.config)
