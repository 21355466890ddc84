#!/usr/bin/env bash
# Large-batch BOR on Kangaroo on one GPU: evaluation success against training time, the time to
# the first update with a warm compilation cache, and training against the env alone at the same
# batch (docs/results.md, "Training throughput").
#   OUT=/tmp/out [JOINT=1] bash benchmarks/train_gpu.sh
# (a cold start spends about 110 s compiling the update and 76 s the evaluator on an H200)
set -u
OUT=${OUT:-/tmp/train_gpu}
mkdir -p "$OUT"
# train.params' GPU defaults, spelled out: 16 minibatches, the phased update (4 PPO epochs at the
# adaptive step size, 12 supervised epochs).
A="num_envs=8192,unroll_length=16,num_minibatches=16,supervision=phased,num_updates_per_batch=4,sup_updates_per_batch=12,learning_rate_schedule=adaptive,learning_rate=1e-5,min_learning_rate=1e-7,sup_learning_rate=5e-4"
sets() { echo "$1" | tr ',' '\n' | sed 's/^/--set /' | tr '\n' ' '; }
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
quiet() { grep -v "Failed to import"; }
python3 benchmarks/time_to_success.py --robot kangaroo --num-timesteps 6000000 --num-evals 7 \
  --timeout 300 --out "$OUT/tts" --config "A:$A,checkpoint_every=20" 2>&1 | quiet | tail -3
# Its policy, for benchmarks/soak.py --learned kangaroo=$OUT/bor_kangaroo_export
[ -d "$OUT/tts/A/export" ] && cp -r "$OUT/tts/A/export" "$OUT/bor_kangaroo_export"
# The same programs again: the persistent cache holds them now.
python3 -m train.run --robot kangaroo --out /tmp/train_gpu_warm --overwrite --num-timesteps 131072 $(sets "$A") \
  2>&1 | grep -E "first update|^update" | head -2
python3 benchmarks/train_throughput.py --robot kangaroo --num-envs 8192 --updates 3 \
  $(sets "${A#num_envs=8192,}") --out "$OUT/throughput.md" 2>&1 | quiet | tail -5
if [ "${JOINT:-0}" = 1 ]; then  # the same batch with the joint loss of eq. 9 at 8 epochs
  python3 benchmarks/time_to_success.py --robot kangaroo --num-timesteps 6000000 --num-evals 7 \
    --timeout 150 --out "$OUT/tts2" --config \
    "E8:num_envs=8192,unroll_length=16,num_minibatches=16,num_updates_per_batch=8,supervision=joint,learning_rate_schedule=fixed,learning_rate=5e-4,checkpoint_every=20" \
    2>&1 | quiet | tail -3
fi
for f in "$OUT"/tts*/*.log; do echo "== $f"; grep -v "^update" "$f" | quiet | tail -4; grep "^update" "$f" | sed -n '1p;$p'; done
# PPO's clip fraction, KL and step size per update of each run
python3 benchmarks/ppo_stats.py "$OUT"/tts*/*/metrics.jsonl --every 5
rm -rf "$OUT"/tts*/*/checkpoints "$OUT"/tts*/*/exports "$OUT"/tts*/*/tb "$OUT"/tts*/*/export
rm -f "$OUT"/tts*/*.log "$OUT"/tts*/rows.jsonl "$OUT"/tts*/*/config.json
