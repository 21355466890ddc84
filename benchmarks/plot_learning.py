"""Learning curves from `train.run` metrics: success, return and episode length vs env steps.

    python benchmarks/plot_learning.py LABEL=runs/bor/metrics.jsonl [LABEL=...] --out docs/curve.png
"""

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(path):
  rows = [json.loads(l) for l in open(path) if l.strip()]
  return [r for r in rows if r.get("episode/return") is not None]


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("runs", nargs="+", help="LABEL=path/to/metrics.jsonl")
  ap.add_argument("--out", required=True)
  ap.add_argument("--title", default="")
  args = ap.parse_args()
  fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
  for spec in args.runs:
    label, path = spec.split("=", 1)
    rows = load(path)
    x = [r["env_steps"] / 1e6 for r in rows]
    for ax, key, name in zip(axes, ("episode/success", "episode/return", "episode/length"),
                             ("success (share of finished episodes)", "episode return",
                              "episode length (control steps)")):
      ax.plot(x, [r[key] for r in rows], label=label)
      ax.set_xlabel("env steps (millions)")
      ax.set_title(name, fontsize=10)
      ax.grid(alpha=0.3)
  axes[0].legend()
  if args.title:
    fig.suptitle(args.title, fontsize=10)
  fig.tight_layout()
  fig.savefig(args.out, dpi=110)
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
