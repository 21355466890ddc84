"""Draws a walking plan: top view (footsteps, VRP, DCM, CoM) and the DCM over time.

    python -m mjx_dcm.plot --robot h1_2 --command 0.2,0,0.2 --seconds 6 --out plan.png
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def simulate(robot_name: str, command, seconds: float, control_dt: float = 0.005, **overrides):
  """Runs the planner from standing at the robot's home pose under a constant command.

  Args:
    robot_name: a `robots.load` name.
    command: (3,) (vx, vy, wz).
    seconds: duration (s).
    control_dt: planner period (s).
    **overrides: `PlannerConfig` overrides.

  Returns:
    (robot, cfg, times (T,), references as a dict of numpy arrays stacked over T).
  """
  import jax
  import jax.numpy as jnp

  import robots
  import mjx_dcm

  robot = robots.load(robot_name)
  cfg = mjx_dcm.PlannerConfig.from_robot(robot, **overrides)
  feet, yaws = mjx_dcm.standing_feet(robot)
  command = jnp.asarray(command, jnp.float32)
  state = mjx_dcm.init(cfg, feet, yaws, 0.0, command)
  n = int(round(seconds / control_dt))
  times = control_dt * jnp.arange(n + 1, dtype=jnp.float32)
  commands = jnp.broadcast_to(command, (n + 1, 3))
  _, refs = jax.jit(lambda s, c, t: mjx_dcm.rollout(cfg, s, c, t))(state, commands, times)
  return robot, cfg, np.asarray(times), {k: np.asarray(v) for k, v in refs._asdict().items()}


def _foot_outline(polygon: np.ndarray) -> np.ndarray:
  """Closed convex outline (m, 2) of a foot's contact points; a line foot gets a thin box."""
  pts = np.asarray(polygon, float)
  if len(pts) <= 2:  # line foot: toe and heel
    ext = 0.5 * np.ptp(pts[:, 0]) if len(pts) > 1 else 0.02
    w = 0.01
    pts = np.array([[ext, w], [ext, -w], [-ext, -w], [-ext, w]]) + pts[:, :2].mean(0)
  centre = pts.mean(0)
  order = np.argsort(np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0]))
  pts = pts[order]
  return np.vstack([pts, pts[:1]])


def draw(robot, cfg, times, refs, command, out: str):
  """Writes the figure to `out`."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig = plt.figure(figsize=(13, 6))
  top = fig.add_subplot(1, 2, 1)
  outline = _foot_outline(robot.foot_polygon)
  colors = ("tab:green", "tab:orange")  # left, right

  def draw_foot(pos, yaw, side, **kw):
    c, s = np.cos(yaw), np.sin(yaw)
    pts = outline @ np.array([[c, s], [-s, c]]) + pos[:2]
    top.plot(pts[:, 0], pts[:, 1], color=colors[side], **kw)
    if kw.get("ls") != "--":
      top.fill(pts[:, 0], pts[:, 1], color=colors[side], alpha=0.12, lw=0)

  # Footsteps actually stepped on: every stance foot of the run, plus the starting feet.
  stance_side = refs["stance_side"]
  seen = set()
  for i in range(len(times)):
    side = int(stance_side[i])
    for row, foot_side in ((0, 1 - side), (1, side)):
      p = refs["footsteps"][i, row]
      key = (foot_side, round(float(p[0]), 4), round(float(p[1]), 4))
      if key not in seen:
        seen.add(key)
        draw_foot(p, refs["footstep_yaw"][i, row], foot_side, lw=1.5)
  # The preview at the end of the run, dashed.
  side = int(stance_side[-1])
  for row in range(2, refs["footsteps"].shape[1]):
    foot_side = side if row % 2 == 1 else 1 - side
    draw_foot(refs["footsteps"][-1, row], refs["footstep_yaw"][-1, row], foot_side, lw=0.8,
              ls="--")
  top.plot(refs["vrp"][:, 0], refs["vrp"][:, 1], color="tab:red", lw=1.0, label="VRP $v_{ref}$")
  top.plot(refs["dcm"][:, 0], refs["dcm"][:, 1], color="tab:blue", lw=1.5,
           label=r"DCM $\xi_{ref}$")
  top.plot(refs["com"][:, 0], refs["com"][:, 1], color="k", lw=1.0, ls=":", label="CoM $x_{ref}$")
  top.plot([], [], color=colors[0], label="left foot")
  top.plot([], [], color=colors[1], label="right foot")
  top.set_aspect("equal", adjustable="datalim")
  top.set_xlabel("x (m)")
  top.set_ylabel("y (m)")
  top.set_title(f"{robot.name}: command (vx, vy, wz) = "
                f"({command[0]:g}, {command[1]:g}, {command[2]:g}), top view")
  top.legend(loc="best", fontsize=8)
  top.grid(alpha=0.3)

  labels = ("x", "y", "z")
  for k in range(3):
    ax = fig.add_subplot(3, 2, 2 * k + 2)
    ax.plot(times, refs["dcm"][:, k], color="tab:blue", label=r"$\xi_{ref}$")
    ax.plot(times, refs["vrp"][:, k], color="tab:red", lw=0.8, label="$v_{ref}$")
    ax.plot(times, refs["com"][:, k], color="k", lw=0.8, ls=":", label="$x_{ref}$")
    for t in times[refs["touchdown"]]:
      ax.axvline(t, color="0.8", lw=0.5)
    ax.set_ylabel(f"{labels[k]} (m)")
    if k == 2:  # z is flat on a flat floor; show it at the scale of the other axes.
      ax.set_ylim(cfg.com_height - 0.1, cfg.com_height + 0.1)
    ax.grid(alpha=0.3)
    if k == 0:
      ax.legend(loc="best", fontsize=8)
      ax.set_title("DCM over time (grey: touchdowns)")
  ax.set_xlabel("time (s)")
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--robot", default="h1_2",
                 help="robot name (robots.names()) or an MJCF biped's path (.xml)")
  p.add_argument("--command", default="0.2,0,0.2", help="vx,vy,wz (m/s, m/s, rad/s)")
  p.add_argument("--seconds", type=float, default=6.0)
  p.add_argument("--dt", type=float, default=0.005, help="planner period (s)")
  p.add_argument("--out", default="plan.png")
  args = p.parse_args(argv)
  try:
    command = [float(c) for c in args.command.split(",")]
  except ValueError:
    p.error(f"--command must be three comma-separated numbers, got {args.command!r}")
  if len(command) != 3:
    p.error(f"--command must be three comma-separated numbers, got {args.command!r}")
  robot, cfg, times, refs = simulate(args.robot, command, args.seconds, args.dt)
  draw(robot, cfg, times, refs, command, args.out)
  clipped = bool(refs["command_clipped"].any())
  n_steps = int(refs["touchdown"].sum())
  print(f"{args.robot}: {n_steps} steps in {args.seconds:g} s, command {command}"
        f"{' (clipped to ' + str(refs['command'][-1].tolist()) + ')' if clipped else ''}; "
        f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
