"""Walking with the model-based controller: every robot, five commands, 10 s each, one backend.

    python benchmarks/walking.py --backend mujoco [--robots kangaroo,h1_2,bruce] [--out table.md] \
        [--iterations N] [--solver qpax|dense|pallas]

Prints a markdown table: fell, survived, mean/max DCM error, mean foot error, achieved vs commanded
velocity, QP fallbacks and torque saturation.
"""

import argparse
import json

from wbc_jax import walk

COMMANDS = {
    "forward 0.2": "0.2,0,0",
    "turn 0.2+0.2": "0.2,0,0.2",
    "lateral 0.1": "0,0.1,0",
    "in place": "0,0,0",
    "sequence /2s": "0.2,0,0;2:0.1,0.1,0;4:0,0,0.3;6:0.3,0,0;8:0,-0.1,0",
}


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--backend", default="mujoco", choices=("mujoco", "mjx"))
  ap.add_argument("--robots", default="kangaroo,h1_2,bruce")
  ap.add_argument("--seconds", type=float, default=10.0)
  ap.add_argument("--out")
  ap.add_argument("--jsonl")
  ap.add_argument("--iterations", type=int, help="override the WBC's QP iteration count")
  ap.add_argument("--solver", help="override the WBC's QP solver")
  ap.add_argument("--contact-model", choices=("points", "wrench"),
                  help="override the WBC's contact force model")
  args = ap.parse_args()
  wbc = {k: v for k, v in (("iterations", args.iterations), ("qp_solver", args.solver),
                           ("contact_model", args.contact_model)) if v is not None}
  lines = ["| robot | command | fell | survived s | DCM mean cm | DCM max cm | foot cm | v achieved "
           "| v commanded | fallbacks | saturation |", "|" + "---|" * 11]
  for robot in args.robots.split(","):
    for label, cmd in COMMANDS.items():
      r = walk.walk(robot, cmd, args.seconds, args.backend, wbc_overrides=wbc or None)
      if args.jsonl:
        with open(args.jsonl, "a") as f:
          f.write(json.dumps(r) + "\n")
      lines.append(
          f"| {robot} | {label} | {r['fell']} | {r['time_survived_s']} | {r['dcm_error_cm_mean']} | "
          f"{r['dcm_error_cm_max']} | {r['foot_error_cm_mean']} | {r['velocity_achieved']} | "
          f"{r['velocity_commanded']} | {r['qp_fallbacks']} | {r['torque_saturation_share']} |")
      print(lines[-1], flush=True)
  table = "\n".join(lines)
  print(table)
  if args.out:
    with open(args.out, "w") as f:
      f.write(f"Backend: {args.backend}, {args.seconds} s per run, WBC overrides {wbc}.\n\n"
              f"{table}\n")


if __name__ == "__main__":
  main()
