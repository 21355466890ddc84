#!/usr/bin/env bash
# A trained BOR policy in the soak: for each robot, BOR at train.run's GPU defaults (evaluation
# success against training time, benchmarks/time_to_success.py), then benchmarks/soak.py on the
# base controller, the oracle and that policy at β = 1.0 and 1.5 (docs/results.md, "Soak").
#   OUT=/tmp/out ROBOTS="h1_2 bruce" [STEPS=6000000] [TIMEOUT=300] [EVALS=3] \
#     [SOAK_STEPS=1000000] [SOAK_ENVS=4096] [PARALLEL=1] bash benchmarks/soak_gpu.sh
# EVALS=0 trains with `python -m train.run` alone (no evaluation, so no evaluator to compile);
# with PARALLEL=1 too, the robots' trainings run side by side on the one GPU (each with its share
# of device memory, so their compiles overlap), and then the soaks one after another, alone.
# TRAIN_EVALS=1 has such a training evaluate its final policy (the paper's protocol, train.run's
# defaults); the evaluator compiles in the background while it trains.
# A robot whose training does not finish within TIMEOUT writes no policy; its soak then runs the
# base controller and the oracle alone.
set -u
OUT=${OUT:-/tmp/soak_gpu}
ROBOTS=${ROBOTS:-"kangaroo h1_2 bruce"}
STEPS=${STEPS:-6000000}
TIMEOUT=${TIMEOUT:-300}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
quiet() { grep -v "Failed to import"; }
source "$(dirname "$0")/side_by_side.sh"
train_only() {  # ROBOT: BOR at train.run's defaults, no evaluation
  mkdir -p "$OUT/$1"
  timeout "$TIMEOUT" python3 -m train.run --robot "$1" --num-timesteps "$STEPS" \
    --out "$OUT/$1/defaults" --overwrite --set checkpoint_every=1000 \
    --set num_evals="${TRAIN_EVALS:-0}" 2>&1 | quiet | tail -3
}
parallel=0
if [ "${EVALS:-3}" = 0 ] && [ "${PARALLEL:-0}" = 1 ]; then parallel=1; fi
if [ "$parallel" = 1 ]; then
  side_by_side train_only $ROBOTS
  for r in $ROBOTS; do echo "== $r training"; cat "$OUT/train_$r.log"; done
fi
for r in $ROBOTS; do
  echo "== $r"
  if [ "${EVALS:-3}" = 0 ]; then
    [ "$parallel" = 1 ] || train_only "$r"  # PARALLEL=1: trained above
  else
    python3 benchmarks/time_to_success.py --robot "$r" --num-timesteps "$STEPS" \
      --num-evals "$EVALS" --timeout "$TIMEOUT" --out "$OUT/$r" \
      --config "defaults:checkpoint_every=1000" 2>&1 | quiet | tail -4
  fi
  policies=base,oracle; learned=()
  if [ -d "$OUT/$r/defaults/export" ]; then
    cp -r "$OUT/$r/defaults/export" "$OUT/export_$r"
    learned=(--learned "$r=$OUT/export_$r")
  fi
  python3 benchmarks/soak.py --robots "$r" --betas 1.0,1.5 --policies "$policies" "${learned[@]}" \
    --steps "${SOAK_STEPS:-1000000}" --envs "${SOAK_ENVS:-4096}" --out "$OUT/soak_$r.md" 2>&1 | quiet | tail -9
  rm -rf "$OUT/$r"/*/checkpoints "$OUT/$r"/*/exports "$OUT/$r"/*/tb "$OUT/$r"/*/export
done
