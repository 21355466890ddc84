"""Imports `mujoco.mjx` once, with the notice about its optional warp backend logged, not printed.

`mujoco.mjx` prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout
when the optional `warp-lang` package is not installed, so every command that imports it would
show them, `--help` included. The packages that use MJX (`wbc_jax`, `train`) import this module
before anything else: those two lines go to `logging.DEBUG`. Anything else printed during the
import, and the same lines when warp is installed but fails to load, still reach stdout.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import sys

_WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx():
  """`mujoco.mjx`, imported with the warp notices moved to `logging.DEBUG` (see the module)."""
  if "mujoco.mjx" in sys.modules:
    return sys.modules["mujoco.mjx"]
  captured = io.StringIO()
  try:
    with contextlib.redirect_stdout(captured):
      from mujoco import mjx  # pylint: disable=g-import-not-at-top
  finally:
    relay(captured.getvalue(), warp_absent=importlib.util.find_spec("warp") is None)
  return mjx


def relay(printed: str, warp_absent: bool) -> None:
  """Writes `printed` (what the import printed) to stdout, less the warp notices when
  `warp_absent`, which go to `logging.DEBUG`."""
  for line in printed.splitlines(keepends=True):
    if warp_absent and line.startswith(_WARP_NOTICES):
      logging.getLogger(__name__).debug("%s", line.rstrip("\n"))
    else:
      sys.stdout.write(line)


mjx = import_mjx()
