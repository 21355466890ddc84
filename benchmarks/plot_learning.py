"""Learning curves from `train.run` metrics vs env steps: success (training episodes as a line,
evaluations of the mean action, `--set num_evals=N`, as dots), episode length, and the supervised
error |mean - (tau* - tau_b)|.

    python benchmarks/plot_learning.py LABEL=runs/bor/metrics.jsonl [LABEL=...] --out docs/curve.png \
        [--checkpoint-evals LABEL=evals.jsonl] [--smooth N] [--print-series]

`--smooth N` draws the training lines as means over windows of N updates, success and length
weighted by the number of episodes that finished in each update (`episode/count`).
`--print-series` also prints every drawn line (panel, label, x, y) as one JSON object a line.

`--checkpoint-evals` adds evaluations made afterwards of a run's saved policies: lines of
`python -m train.evaluate --checkpoint runs/bor/exports/<step> --json` (they carry `env_steps`),
drawn as squares in the colour of the run with the same LABEL.
"""

import argparse
import json

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(path):
  rows = [json.loads(l) for l in open(path) if l.strip()]
  evals = [r for r in rows if r.get("eval/success") is not None]
  return [r for r in rows if r.get("episode/return") is not None], evals


def smooth(values, weights, n):
  """Trailing means over windows of `n` updates, weighted (updates with weight 0 count not)."""
  v = np.asarray([np.nan if x is None else x for x in values], dtype=float)
  w = np.asarray(weights, dtype=float) * np.isfinite(v)
  if n <= 1:
    return v
  kernel = np.ones(n)
  num = np.convolve(np.where(w > 0, v, 0.0) * w, kernel)[:len(v)]
  den = np.convolve(w, kernel)[:len(v)]
  with np.errstate(invalid="ignore", divide="ignore"):
    return np.where(den > 0, num / den, np.nan)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("runs", nargs="+", help="LABEL=path/to/metrics.jsonl")
  ap.add_argument("--out", required=True)
  ap.add_argument("--title", default="")
  ap.add_argument("--checkpoint-evals", action="append", default=[], metavar="LABEL=PATH")
  ap.add_argument("--smooth", type=int, default=1, metavar="N",
                  help="mean the training lines over windows of N updates (default 1: raw)")
  ap.add_argument("--print-series", action="store_true",
                  help="also print every drawn line as JSON: panel, label, x, y")
  args = ap.parse_args()
  fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
  names = ("success", "episode length (control steps)", "supervised error (N·m, mean |.|)")
  colors = {}
  for spec in args.runs:
    label, path = spec.split("=", 1)
    rows, evals = load(path)
    x = [r["env_steps"] / 1e6 for r in rows]
    count = [r.get("episode/count", 1.0) or 0.0 for r in rows]
    k = args.smooth
    line, = axes[0].plot(x, smooth([r["episode/success"] for r in rows], count, k),
                         label=f"{label} (training)")
    colors[label] = line.get_color()
    if evals:
      axes[0].plot([r["eval/env_steps"] / 1e6 for r in evals], [r["eval/success"] for r in evals],
                   "o--", color=line.get_color(), label=f"{label} (eval, 5 s)")
    axes[1].plot(x, smooth([r["episode/length"] for r in rows], count, k), color=line.get_color(),
                 label=label)
    axes[2].plot(x, smooth([r.get("policy/sup_error") for r in rows], [1.0] * len(rows), k),
                 color=line.get_color(), label=label)
  for spec in args.checkpoint_evals:
    label, path = spec.split("=", 1)
    rows = sorted((json.loads(l) for l in open(path) if l.strip()), key=lambda r: r["env_steps"])
    n = rows[0]["episodes"] if rows else 0
    axes[0].plot([r["env_steps"] / 1e6 for r in rows], [r["success_rate"] / 100 for r in rows], "s",
                 color=colors.get(label), mfc="none", label=f"{label} (checkpoint eval, {n} ep.)")
  for ax, name in zip(axes, names):
    ax.set_xlabel("env steps (millions)")
    ax.set_title(name, fontsize=10)
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=6, loc="lower right", framealpha=0.85)
  axes[1].legend(fontsize=7)
  if args.title:
    fig.suptitle(args.title, fontsize=10)
  if args.print_series:
    for ax, name in zip(axes, names):
      for line in ax.get_lines():
        print(json.dumps({"panel": name, "label": line.get_label(),
                          "x": [float(v) for v in line.get_xdata()],
                          "y": [float(v) for v in line.get_ydata()]}))
  fig.tight_layout()
  fig.savefig(args.out, dpi=110)
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
