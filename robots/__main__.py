"""`python -m robots NAME [--json] [--image out.png]`: a robot's figures, or a picture of it."""

import argparse
import sys

import robots


def _render(robot, path: str) -> str | None:
  """Renders the robot standing at `home`; returns an error string if rendering is unavailable."""
  import mujoco
  import numpy as np
  try:
    renderer = mujoco.Renderer(robot.mj_model, height=480, width=640)
  except Exception as e:  # no GL context on this machine
    return f"offscreen rendering is not available here ({type(e).__name__}: {e}); try MUJOCO_GL=egl or osmesa"
  data = mujoco.MjData(robot.mj_model)
  data.qpos[:] = robot.home_qpos
  mujoco.mj_forward(robot.mj_model, data)
  cam = mujoco.MjvCamera()
  cam.lookat[:] = [0.0, 0.0, 0.5 * robot.standing_height()]
  cam.distance = 2.2 * robot.standing_height()
  cam.azimuth, cam.elevation = 135.0, -15.0
  renderer.update_scene(data, camera=cam)
  pixels = renderer.render()
  from PIL import Image
  Image.fromarray(np.asarray(pixels)).save(path)
  return None


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m robots", description=__doc__)
  parser.add_argument("name", help=f"one of: {', '.join(robots.names())}, or an MJCF file "
                      "(imported by robots.import_mjcf)")
  parser.add_argument("--json", action="store_true", help="print the summary as JSON")
  parser.add_argument("--image", metavar="PNG", help="render the robot standing to this file")
  args = parser.parse_args(argv)
  try:
    robot = robots.load(args.name)
  except robots.RobotError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.image:
    err = _render(robot, args.image)
    if err:
      print(f"error: {err}", file=sys.stderr)
      return 1
    print(f"wrote {args.image}")
    return 0
  if args.json:
    print(robot.summary_json())
  else:
    s = robot.summary()
    print(f"{s['name']}: {s['mass_kg']:.2f} kg, {s['height_m']:.3f} m tall, {s['dof_per_leg']} DoF per leg, "
          f"{s['foot']} feet ({s['contact_points_per_foot']} contact points each)")
    print(f"  nq={s['nq']} nv={s['nv']} nu={s['nu']}, nominal CoM height {s['com_height_m']:.3f} m")
    g = s["gait"]
    print(f"  gait: step {g['step_duration']} s ({100 * g['double_support_fraction']:.0f}% double support), "
          f"stance width {g['stance_width']} m, swing height {g['swing_height']} m")
  return 0


if __name__ == "__main__":
  sys.exit(main())
