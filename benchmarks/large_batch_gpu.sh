#!/usr/bin/env bash
# BOR on Kangaroo at 8192 envs on one GPU, configuration against configuration: evaluation
# success against training time, PPO's clip fraction, KL and std per update, and the update's
# share of the step (docs/results.md, "BOR at 8192 envs on one GPU"). Each configuration is one
# train.run; the env's rollout program is the same for all of them and loads from the persistent
# compilation cache after the first.
#   OUT=/tmp/out [RUNS="E8 P4_8 P2_6 E4 E4_lr2.5e-4 E4_cap-1.5 E8_adaptive"] \
#     [STEPS=6000000] [TIMEOUT=200] [KEEP_EXPORT=RUN] bash benchmarks/large_batch_gpu.sh
set -u
OUT=${OUT:-/tmp/large_batch}
RUNS=${RUNS:-"E8 P4_8"}
STEPS=${STEPS:-6000000}
TIMEOUT=${TIMEOUT:-200}
mkdir -p "$OUT"
base="num_envs=8192,unroll_length=16,num_minibatches=16,checkpoint_every=1000"
phased="learning_rate_schedule=adaptive,learning_rate=1e-5,min_learning_rate=1e-7,sup_learning_rate=5e-4"
# The joint loss of eq. 9 at a fixed step size (the large-batch default before the phased update)
joint="supervision=joint,learning_rate_schedule=fixed,learning_rate=5e-4"
preset() {
  case "$1" in
    E8) echo "$base,$joint,num_updates_per_batch=8" ;;
    E4) echo "$base,$joint,num_updates_per_batch=4" ;;
    E4_lr2.5e-4) echo "$base,$joint,num_updates_per_batch=4,learning_rate=2.5e-4" ;;
    E4_cap-1.5) echo "$base,$joint,num_updates_per_batch=4,network.max_log_std=-1.5" ;;
    E8_adaptive) echo "$base,$joint,num_updates_per_batch=8,learning_rate_schedule=adaptive" ;;
    # The phased update: PPO epochs at rsl_rl's adaptive step size (desired KL 0.01, from 1e-5,
    # floor 1e-7), then supervised epochs at 5e-4.
    P4_8) echo "$base,supervision=phased,num_updates_per_batch=4,sup_updates_per_batch=8,$phased" ;;
    P2_6) echo "$base,supervision=phased,num_updates_per_batch=2,sup_updates_per_batch=6,$phased" ;;
    *) echo "large_batch_gpu.sh: unknown run $1" >&2; return 1 ;;
  esac
}
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
configs=()
for r in $RUNS; do configs+=(--config "$r:$(preset "$r")") || exit 2; done
python3 benchmarks/time_to_success.py --robot kangaroo --num-timesteps "$STEPS" --num-evals 6 \
  --timeout "$TIMEOUT" --out "$OUT/tts" "${configs[@]}" 2>&1 | grep -v "Failed to import" | tail -8
python3 benchmarks/ppo_stats.py "$OUT"/tts/*/metrics.jsonl --every 6
# KEEP_EXPORT=RUN keeps that run's final policy, for benchmarks/soak.py --learned kangaroo=DIR
if [ -n "${KEEP_EXPORT:-}" ] && [ -d "$OUT/tts/$KEEP_EXPORT/export" ]; then
  cp -r "$OUT/tts/$KEEP_EXPORT/export" "$OUT/export_$KEEP_EXPORT"
fi
rm -rf "$OUT"/tts/*/checkpoints "$OUT"/tts/*/exports "$OUT"/tts/*/tb "$OUT"/tts/*/export
rm -f "$OUT"/tts/*.log
