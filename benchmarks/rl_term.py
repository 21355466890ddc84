"""How much the RL term of eq. 9 acts: PPO's clip fraction, KL and loss terms per configuration.

    python benchmarks/rl_term.py --robot kangaroo --num-envs 32 --updates 12 [--out table.md] \
        [--config NAME:key=value,key=value ...]

Each configuration trains BOR from the same seed for `--updates` updates (in process, through
`train.train`, at this backend's `train.params` defaults plus the configuration's overrides) and
the table gives, over the first and the last third of the updates: the fraction of samples whose
PPO ratio left [1 - eps, 1 + eps] (clip fraction) and the k3 KL to the behaviour policy, in the
steps that descend PPO's surrogate (every step of the joint loss; the PPO phase of
`supervision=phased`); the clipped surrogate |L_clip| beside the weighted supervised loss
w_sup L_sup (eq. 9); the KL that the supervised phase reaches; the policy's std; and the
supervised error |mu - (tau* - tau_b)| (N·m) on each update's first epoch, where every minibatch
is new to the update. PPO's usual range is a clip fraction of 0.1-0.3 and a KL of 0.01-0.05.

Without `--config`, the configurations are the joint loss of eq. 9, the phased update
(`supervision=phased`: PPO epochs on w_rl L_rl, then supervised epochs on w_sup L_sup), and the
phased update with rsl_rl's adaptive step size in its PPO phase (desired KL 0.01).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from typing import Any, Dict, List

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DEFAULT_CONFIGS = ["joint:supervision=joint", "phased:supervision=phased",
                   "phased adaptive:supervision=phased,learning_rate_schedule=adaptive"]
KEYS = ("policy/clip_fraction", "policy/kl", "loss/policy", "loss/sup", "policy/std",
        "policy/sup_error_first_epoch", "sup/kl")


def parse_config(text: str):
  name, _, body = text.partition(":")
  if not name:
    raise SystemExit(f"rl_term.py: --config {text!r} needs NAME:key=value,...")
  sets = {}
  for item in filter(None, body.split(",")):
    key, eq, value = item.partition("=")
    if not eq:
      raise SystemExit(f"rl_term.py: --config {text!r}: {item!r} is not key=value")
    sets[key.strip()] = value.strip()
  return name, sets


def summarize(rows: List[Dict[str, Any]], w_sup: float) -> Dict[str, Any]:
  updates = [r for r in rows if "update" in r]
  third = max(len(updates) // 3, 1)
  out = {}
  for part, sel in (("first", updates[:third]), ("last", updates[-third:])):
    for k in KEYS:
      vals = [r[k] for r in sel if k in r]
      out[f"{part} {k}"] = float(np.mean(vals)) if vals else float("nan")
    out[f"{part} sup_w"] = w_sup * out[f"{part} loss/sup"]
  out["updates"] = len(updates)
  out["steps_per_s"] = float(np.median([r["steps_per_second"] for r in updates[1:]] or [np.nan]))
  return out


def lr_text(s: Dict[str, Any]) -> str:
  """The step size: the PPO steps' (and its schedule), then the supervised phase's if apart."""
  text = f"{s['lr']:g} ({s['schedule']})"
  return text if s["sup_lr"] is None else f"{text}; sup {s['sup_lr']:g}"


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--robot", default="kangaroo")
  p.add_argument("--method", default="bor")
  p.add_argument("--num-envs", type=int, default=32)
  p.add_argument("--unroll-length", type=int, default=None)
  p.add_argument("--updates", type=int, default=12)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--config", action="append", default=None, metavar="NAME:key=value,...")
  p.add_argument("--out", default=None, help="also write the table to this Markdown file")
  args = p.parse_args(argv)
  configs = [parse_config(c) for c in (args.config or DEFAULT_CONFIGS)]

  import jax
  import train
  from train import api

  results = []
  for name, sets in configs:
    overrides = dict(sets)
    if args.unroll_length:
      overrides.setdefault("unroll_length", args.unroll_length)
    with tempfile.TemporaryDirectory() as tmp:
      run = os.path.join(tmp, "run")
      cfg = api.resolve_config(args.robot, args.method, run,
                               overrides={"num_envs": args.num_envs, **overrides})
      steps = args.updates * cfg.num_envs * cfg.unroll_length
      t0 = time.perf_counter()
      out = train.train(args.robot, args.method, out=run,
                        num_envs=args.num_envs, num_timesteps=steps, seed=args.seed,
                        overrides={"num_evals": 0, **overrides}, verbose=False,
                        progress_bar=False)
      wall = time.perf_counter() - t0
    s = summarize(out.metrics, out.config.w_sup)
    s.update(name=name, wall_s=wall, phases=" + ".join(
        f"{n} {p}" for p, n in out.config.phases),
             minibatches=out.config.num_minibatches, lr=out.config.learning_rate,
             schedule=out.config.learning_rate_schedule,
             sup_lr=(out.config.sup_learning_rate or out.config.learning_rate
                     if out.config.supervision == "phased" else None))
    results.append(s)
    print(f"{name}: {s['updates']} updates in {wall:.0f} s", flush=True)

  header = ("| configuration | epochs, minibatches, lr | PPO clip fraction (first → last third) | "
            "PPO KL | abs L_clip | w_sup L_sup | KL of the supervised phase | std (N·m) | "
            "supervised error on fresh experience (N·m) |")
  lines = [f"{args.robot}, {args.method}, {args.num_envs} envs, {results[0]['updates']} updates, "
           f"seed {args.seed}, {jax.devices()[0].device_kind}", "", header,
           "|" + "---|" * 9]
  f = lambda s, k, fmt: f"{s['first ' + k]:{fmt}} → {s['last ' + k]:{fmt}}"
  for s in results:
    lines.append(
        f"| {s['name']} | {s['phases']}, {s['minibatches']}, {lr_text(s)} | "
        f"{f(s, 'policy/clip_fraction', '.2f')} | {f(s, 'policy/kl', '.3g')} | "
        f"{abs(s['first loss/policy']):.3g} → {abs(s['last loss/policy']):.3g} | "
        f"{f(s, 'sup_w', '.3g')} | {f(s, 'sup/kl', '.3g')} | {f(s, 'policy/std', '.2f')} | "
        f"{f(s, 'policy/sup_error_first_epoch', '.2f')} |")
  table = "\n".join(lines)
  print(table)
  if args.out:
    with open(args.out, "w") as fh:
      fh.write(table + "\n")


if __name__ == "__main__":
  main()
