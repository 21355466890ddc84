"""Evaluation success against training time: `train.run` runs, one per configuration.

    python benchmarks/time_to_success.py --robot kangaroo --num-timesteps 6000000 --num-evals 7 \
        --out /tmp/tts --config NAME:key=value,key=value [--config ...] [--timeout 300]

Each configuration is one `python -m train.run --robot R --method bor ... --set key=value` run
(the robot's `train.run` defaults on this backend, then the configuration's `--set`s) with
`num_evals` evaluations of the mean action (128 episodes of the paper's 5 s protocol by default).
The table gives, per run: the training throughput (median control steps/s over updates, compile
excluded), the rollout / update split, the time to the first update (from the trainer's start;
the rows add `setup_s`, the env, controller and training setup before it), and
the evaluation success at each evaluation against the training time spent until then (the
updates' own time: compiling and evaluating are not counted), with the training time at which
success first reached 80% and 95%.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any, Dict, List


def run(name: str, sets: List[str], args) -> Dict[str, Any]:
  out = os.path.join(args.out, name)
  cmd = [sys.executable, "-m", "train.run", "--robot", args.robot, "--method", args.method,
         "--num-timesteps", str(args.num_timesteps), "--out", out, "--overwrite",
         "--set", f"num_evals={args.num_evals}", "--set", f"checkpoint_every={10**6}"]
  for s in sets:
    cmd += ["--set", s]
  t0 = time.perf_counter()
  with open(os.path.join(args.out, f"{name}.log"), "w") as log:
    try:
      rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT,
                          timeout=args.timeout).returncode
    except subprocess.TimeoutExpired:
      rc = "timeout"
  wall = time.perf_counter() - t0
  return {"name": name, "rc": rc, "wall_s": wall, "sets": sets, **summarize(out)}


def summarize(out: str) -> Dict[str, Any]:
  """A `train.run` folder's figures: its config, the steady-state throughput and rollout /
  update split (the updates after the first), the first update's times and their split, the
  evaluator's compile, and the evaluations against training time (with the first times at 80%
  and 95%). Also used by `benchmarks/compile_gpu.sh`."""
  rows = []
  path = os.path.join(out, "metrics.jsonl")
  if os.path.exists(path):
    rows = [json.loads(l) for l in open(path) if l.strip()]
  updates = [r for r in rows if "update" in r]
  train_s = {r["env_steps"]: r["time/training_s"] for r in updates}
  train_s[0] = 0.0
  evals = sorted(((train_s.get(r["eval/env_steps"], float("nan")), r["eval/env_steps"],
                   r["eval/success"]) for r in rows if r.get("eval/success") is not None))
  sps = sorted(r["steps_per_second"] for r in updates[1:]) or [float("nan")]
  first = lambda thr: next((t for t, _, s in evals if s >= thr), None)
  cfg = {}
  if os.path.exists(os.path.join(out, "config.json")):
    cfg = json.load(open(os.path.join(out, "config.json")))
  return {
      "num_envs": cfg.get("num_envs"), "unroll": cfg.get("unroll_length"),
      "minibatches": cfg.get("num_minibatches"), "epochs": cfg.get("num_updates_per_batch"),
      "lr": cfg.get("learning_rate"),
      "steps_per_s": sps[len(sps) // 2],
      "rollout_ms": 1e3 * _median([r["time/rollout_s"] for r in updates[1:]]),
      "update_ms": 1e3 * _median([r["time/update_s"] for r in updates[1:]]),
      "compile_s": updates[0]["time/compile_s"] if updates else float("nan"),
      "first_update_s": updates[0]["time/wall_s"] if updates else float("nan"),
      "setup_s": updates[0].get("time/setup_s", float("nan")) if updates else float("nan"),
      # the first update's split of compile_s (train.trainer)
      **{k: updates[0].get(f"time/{k}", float("nan")) if updates else float("nan")
         for k in ("init_s", "reset_s", "rollout_compile_s", "update_compile_s",
                   # the setup's split (train.api)
                   "setup_backend_s", "setup_env_s", "setup_ppo_s")},
      "eval_compile_s": next((r["time/first_eval_compile_s"] for r in rows
                              if "time/first_eval_compile_s" in r), float("nan")),
      "evals": [(round(t, 1), s, round(100 * v, 1)) for t, s, v in evals],
      "t80": first(0.8), "t95": first(0.95),
  }


def _median(x):
  x = sorted(x)
  return x[len(x) // 2] if x else float("nan")


def table(rows: List[Dict[str, Any]], header: str) -> str:
  out = [header, "",
         "| run | envs | T | minibatches x epochs | lr | training steps/s | rollout / update ms | "
         "compile s (train, eval) | success % at training s | 80% at | 95% at |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    curve = ", ".join(f"{v:.0f}@{t:.0f}" for t, _, v in r["evals"])
    at = lambda t: "-" if t is None else f"{t:.0f} s"
    out.append(f"| {r['name']} | {r['num_envs']} | {r['unroll']} | {r['minibatches']} x "
               f"{r['epochs']} | {r['lr']} | {r['steps_per_s']:,.0f} | {r['rollout_ms']:.0f} / "
               f"{r['update_ms']:.0f} | {r['compile_s']:.0f}, {r['eval_compile_s']:.0f} | {curve} | "
               f"{at(r['t80'])} | {at(r['t95'])} |")
  return "\n".join(out)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default="kangaroo")
  ap.add_argument("--method", default="bor")
  ap.add_argument("--num-timesteps", type=int, default=6_000_000)
  ap.add_argument("--num-evals", type=int, default=7)
  ap.add_argument("--config", action="append", default=[], metavar="NAME:key=value,...",
                  help="one run (repeatable); NAME alone runs the defaults")
  ap.add_argument("--timeout", type=float, default=600, help="s per run")
  ap.add_argument("--out", required=True)
  args = ap.parse_args()
  os.makedirs(args.out, exist_ok=True)
  rows = []
  for spec in args.config or ["defaults"]:
    name, _, sets = spec.partition(":")
    rows.append(run(name, [s for s in sets.split(",") if s], args))
    print(json.dumps(rows[-1]), flush=True)
  with open(os.path.join(args.out, "rows.jsonl"), "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
  import jax  # pylint: disable=g-import-not-at-top  (after the runs: the GPU is theirs)
  dev = jax.devices()[0]
  text = table(rows, f"{args.robot} {args.method}, {dev.device_kind}: evaluation success against "
               f"training time ({args.num_timesteps:,} steps, {args.num_evals} evaluations)")
  print(text)
  with open(os.path.join(args.out, "table.md"), "w") as f:
    f.write(text + "\n")


if __name__ == "__main__":
  main()
