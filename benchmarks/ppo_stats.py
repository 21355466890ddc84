"""PPO's statistics per update of `train.run` folders' metrics: clip fraction, KL, step size,
std, supervised error and the rollout / update split, every `--every`-th update and the last.

    python benchmarks/ppo_stats.py RUN/metrics.jsonl [...] [--every 5]
"""

from __future__ import annotations

import argparse
import json
import os

# The PPO steps' statistics (every step of the joint loss; the PPO phase of the phased update),
# then the supervised phase's KL (phased update only), the std, the supervised error on each
# update's first epoch and the update's split.
COLUMNS = ("update", "env_steps", "policy/clip_fraction", "policy/kl",
           "optimizer/learning_rate", "sup/kl", "policy/std", "policy/sup_error_first_epoch",
           "time/rollout_s", "time/update_s")


def rows(path: str):
  """The update rows of a metrics.jsonl (a torn last line is skipped)."""
  out = []
  for line in open(path):
    try:
      row = json.loads(line)
    except json.JSONDecodeError:
      continue
    if "update" in row:
      out.append(row)
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("metrics", nargs="+")
  p.add_argument("--every", type=int, default=5)
  args = p.parse_args(argv)
  if args.every < 1:
    raise SystemExit(f"ppo_stats.py: --every must be >= 1, got {args.every}")
  for path in args.metrics:
    print(f"== {path}")
    if not os.path.isfile(path):
      print("no metrics here")
      continue
    ups = rows(path)
    print(" ".join(c.replace("policy/", "").replace("time/", "") for c in COLUMNS))
    picked = ups[::args.every] + ([ups[-1]] if ups and (len(ups) - 1) % args.every else [])
    for r in picked:
      print(" ".join("-" if r.get(c) is None else
                     (str(r[c]) if isinstance(r[c], int) else f"{r[c]:.4g}") for c in COLUMNS))


if __name__ == "__main__":
  main()
