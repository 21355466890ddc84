"""The premise of the randomized env: oracle walks under full randomization, base does not, and MBC
degrades with β (the paper's Tables II and IV, scripted rows). Runs `train.evaluate` per row.

    python benchmarks/premise.py [--robots kangaroo,h1_2,bruce] [--episodes 10] [--out table.md]
"""

import argparse
import json

from train import evaluate
from train.envs.biped import EnvConfig


DEFAULT_CONTACT = "the robot's default (wrench for flat feet, points for line feet)"


def metric_cells(r: dict) -> str:
  """The paper's metrics of one `train.evaluate.evaluate` result as markdown table cells."""
  d, f = r["dcm_tracking_cm"], r["foot_tracking_cm"]
  return (f"{r['success_rate']:.0f} | {d[0]:.2f} ± {d[1]:.2f} | {f[0]:.2f} ± {f[1]:.2f} | "
          f"{r['return']:.0f} | {r['wall_time_s']} |")


def append_jsonl(path, r: dict):
  if path:
    with open(path, "a") as f:
      f.write(json.dumps(r) + "\n")


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robots", default="kangaroo,h1_2,bruce")
  ap.add_argument("--episodes", type=int, default=10)
  ap.add_argument("--mbc-robot", default="kangaroo")
  ap.add_argument("--mbc-betas", default="0.1,0.3,0.5,0.7")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out")
  ap.add_argument("--jsonl")
  ap.add_argument("--contact-model", choices=("points", "wrench"),
                  help="the WBCs' contact force model (default: the robot's; wrench for flat "
                       "feet, points for line feet)")
  args = ap.parse_args()
  env_config = EnvConfig(contact_model=args.contact_model or None)
  rows = [(r, p, 1.0) for r in args.robots.split(",") if r for p in ("oracle", "base")]
  rows += [(args.mbc_robot, "mbc", float(b)) for b in args.mbc_betas.split(",") if b]
  lines = ["| robot | policy | beta | success % | DCM cm | foot cm | return | wall s |",
           "|---|---|---|---|---|---|---|---|"]
  for robot, policy, beta in rows:
    r = evaluate.evaluate(robot, policy, beta, args.episodes, args.seed,
                          env_config=env_config)
    append_jsonl(args.jsonl, r)
    lines.append(f"| {robot} | {policy} | {beta} | " + metric_cells(r))
    print(lines[-1], flush=True)
    if args.out:
      with open(args.out, "w") as f:
        f.write(f"{args.episodes} episodes of 5 s per row, seed {args.seed}, CPU (MJX), "
                f"contact model {args.contact_model or DEFAULT_CONTACT}.\n\n"
                + "\n".join(lines) + "\n")


if __name__ == "__main__":
  main()
