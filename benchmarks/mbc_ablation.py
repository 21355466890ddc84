"""Where MBC's failures come from: MBC under one group of Table I's randomization at a time.

    python benchmarks/mbc_ablation.py [--robot kangaroo] [--beta 1.0] [--episodes 10] \
        [--groups all,none,noise,model,efficiency,delay,all_but_noise] [--filter-ms 5,20] \
        [--wbc k_xi=2 [--wbc k_xi=1]] [--policies mbc,oracle] [--out table.md] [--jsonl rows.jsonl]

Each row runs `train.evaluate` (MBC, the paper's protocol: 5 s episodes, command changed every 2 s)
with the randomization of Table I at level β restricted to one group; every other group is switched
off (zero noise, nominal model fields, α = 1, no delay). `--beta` may list several levels (a β
sweep). The groups:

    noise       sensor noise on torso pose and velocity and on the joints
    model       body mass, joint friction, joint damping and floor friction (the true model)
    efficiency  motor efficiency α_decay
    delay       the 2-4 ms actuation delay (not scaled by β, as in Table I)
    all         everything (the paper's setting); none: nothing (a sanity row)
    all_but_X   everything except group X

`--filter-ms` lists time constants of MBC's low-pass filter on its noisy state (the paper gives
none; `EnvConfig.mbc_filter_time_constant` is 5 ms); each group runs with each of them.

`--wbc name=value[,name=value]` replaces WBC gains (`EnvConfig.wbc_overrides`, e.g. `--wbc
k_xi=2`; the paper gives none); it may be repeated, and each setting runs every row.
`--policies` adds rows of other scripted policies (e.g. `oracle,mbc`) under the same settings.
"""

import argparse
import dataclasses

from premise import append_jsonl, metric_cells
from train import evaluate
from train.envs import randomize
from train.envs.biped import EnvConfig, parse_wbc_overrides

_OFF = {
    "noise": dict(noise_torso_pos=0.0, noise_torso_rot=0.0, noise_lin_vel=0.0, noise_ang_vel=0.0,
                  noise_joint_pos=0.0, noise_joint_vel=0.0),
    "model": dict(mass=(0.0, 0.0), frictionloss=(0.0, 0.0), damping=(0.0, 0.0),
                  floor_friction=(0.0, 0.0)),
    "efficiency": dict(efficiency=(0.0, 0.0)),
    "delay": dict(delay_ms=(0, 0)),
}


def randomization_for(group: str) -> randomize.Randomization:
  """Table I restricted to `group` (see the module docstring)."""
  if group == "all":
    off = []
  elif group == "none":
    off = list(_OFF)
  elif group.startswith("all_but_") and group[len("all_but_"):] in _OFF:
    off = [group[len("all_but_"):]]
  elif group in _OFF:
    off = [g for g in _OFF if g != group]
  else:
    raise ValueError(f"unknown randomization group {group!r}; choose from {sorted(_OFF)}, "
                     "all, none or all_but_<group>")
  kwargs = {}
  for g in off:
    kwargs.update(_OFF[g])
  return dataclasses.replace(randomize.Randomization(), **kwargs)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robot", default="kangaroo")
  ap.add_argument("--beta", default="1.0", help="one or more randomization levels, comma-separated")
  ap.add_argument("--episodes", type=int, default=10)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--groups", default="all,none,noise,model,efficiency,delay,all_but_noise")
  ap.add_argument("--filter-ms", default=f"{1e3 * EnvConfig().mbc_filter_time_constant:g}",
                  help="MBC filter time constants (ms), comma-separated; default: the env's")
  ap.add_argument("--wbc", action="append", default=None,
                  help="WBC gain overrides name=value[,name=value]; repeat for several settings")
  ap.add_argument("--policies", default="mbc", help="scripted policies, comma-separated")
  ap.add_argument("--out")
  ap.add_argument("--jsonl")
  args = ap.parse_args()
  try:
    wbcs = [parse_wbc_overrides(w) for w in (args.wbc or [""])]
  except ValueError as e:
    ap.error(str(e))
  policies = [p for p in args.policies.split(",") if p]
  filters = [float(x) for x in args.filter_ms.split(",") if x]
  betas = [float(x) for x in args.beta.split(",") if x]
  groups = [g for g in args.groups.split(",") if g]
  rands = {g: randomization_for(g) for g in groups}  # fail on a bad group before any compile
  wbc_flags = "".join(f" --wbc {w}" for w in (args.wbc or []))
  lines = [f"{args.policies} on {args.robot}, {args.episodes} episodes of 5 s per row, seed "
           f"{args.seed}, CPU (MJX). Command: `python benchmarks/mbc_ablation.py --robot "
           f"{args.robot} --beta {args.beta} --episodes {args.episodes} --seed {args.seed} "
           f"--groups {args.groups} --filter-ms {args.filter_ms}"
           f" --policies {args.policies}{wbc_flags}`.", "",
           "| WBC | policy | beta | randomized | filter ms | success % | DCM cm | foot cm | return "
           "| wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
  rows = [(w, p, b, g, ms) for w in wbcs for p in policies for b in betas for g in groups
          for ms in (filters if p == "mbc" else filters[:1])]
  for w, p, b, g, ms in rows:
    r = evaluate.evaluate(args.robot, p, b, args.episodes, args.seed,
                          env_config=EnvConfig(randomization=rands[g], wbc_overrides=w,
                                               mbc_filter_time_constant=ms / 1e3))
    label = ",".join(f"{k}={v:g}" for k, v in w) or "default"
    r.update(group=g, filter_ms=ms, wbc=label)
    append_jsonl(args.jsonl, r)
    lines.append(f"| {label} | {p} | {b:g} | {g} | {ms if p == 'mbc' else '-'} | "
                 + metric_cells(r))
    print(lines[-1], flush=True)
    if args.out:
      with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
  main()
