"""Walk a robot with the model-based controller (DCM planner + whole-body QP), no randomization.

    python -m wbc_jax.walk --robot h1_2 --command "0.2,0,0;4:0,0,0.2" --seconds 10 \
        --backend {mujoco,mjx} [--json] [--video out.mp4]

Physics at 1 kHz, control at 200 Hz, torques held between control ticks (`wbc_jax.walking`).
`--backend mujoco` steps C MuJoCo on the CPU with the same jitted controller (the dynamics pytree
comes from `wbc_jax.from_mujoco`); `--backend mjx` runs the whole control step, physics included,
in JAX.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time as _time
from typing import Sequence

import robots
from wbc_jax import render
from wbc_jax import walking

BACKENDS = ("mujoco", "mjx")


def walk(robot_name: str, command: str, seconds: float, backend: str = "mujoco",
         video: str | None = None, planner_overrides=None, wbc_overrides=None) -> dict:
  """Walks `robot_name` for `seconds` on the command schedule `command` (see the module).

  A command outside the planner's range is clipped to it, with a logged warning that names the
  range.

  Raises:
    ValueError: a malformed or non-finite command, `seconds` under one control period, or an
      unknown backend.
    RuntimeError: `video` is set and no video writer is usable (before anything runs).
    robots.RobotError: an unknown robot.
  """
  if not (math.isfinite(seconds) and seconds >= walking.CTRL_DT):
    raise ValueError(f"seconds must be a finite number >= {walking.CTRL_DT:g} (one control "
                     f"period), got {seconds}")
  if backend not in BACKENDS:
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
  schedule = walking.parse_commands(command)
  if video:
    render.check_video_writer()
  robot = robots.load(robot_name)
  ctl = walking.WalkingController.for_robot(robot, planner_overrides, wbc_overrides)
  for warning in walking.out_of_range_commands(schedule, ctl.planner_cfg):
    logging.getLogger(__name__).warning("%s", warning)
  frames = [] if video else None
  runner = {"mujoco": walking.run_mujoco, "mjx": walking.run_mjx}[backend]
  t0 = _time.perf_counter()
  log, did_fall, survived = runner(robot, ctl, schedule, seconds, frames)
  out = walking.summarize(log, did_fall, survived, seconds)
  out.update(robot=robot_name, backend=backend, command=command,
             wall_time_s=round(_time.perf_counter() - t0, 2))
  if video:
    render.write_video(video, frames)
    out["video"] = video
  return out


def main(argv: Sequence[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="python -m wbc_jax.walk", description=__doc__.split("\n")[0])
  ap.add_argument("--robot", required=True,
                  help=", ".join(robots.names()) + ", or an MJCF biped's path (.xml)")
  ap.add_argument("--command", default="0.2,0,0", help="VX,VY,WZ[;T2:VX,VY,WZ...]")
  ap.add_argument("--seconds", type=float, default=10.0)
  ap.add_argument("--backend", choices=BACKENDS, default="mujoco")
  ap.add_argument("--json", action="store_true", help="print only the JSON")
  ap.add_argument("--video", help="write an mp4 (needs the notebook extra and offscreen GL)")
  args = ap.parse_args(argv)
  if not (math.isfinite(args.seconds) and args.seconds >= walking.CTRL_DT):
    raise SystemExit(f"error: --seconds must be a finite number >= {walking.CTRL_DT:g} (one "
                     f"control period), got {args.seconds}")
  if args.video:
    try:
      render.check_video_writer()
    except RuntimeError as e:
      raise SystemExit(f"error: --video: {e}") from None
  try:
    out = walk(args.robot, args.command, args.seconds, args.backend, args.video)
  except (robots.RobotError, ValueError) as e:
    raise SystemExit(f"error: {e}") from None
  if args.json:
    print(json.dumps(out))
  else:
    print(json.dumps(out, indent=2))
  return 0 if not out["fell"] else 1


if __name__ == "__main__":
  sys.exit(main())
