#!/usr/bin/env bash
# Time to the first update on one GPU (docs/results.md, "Training: time to the first update"):
# `python -m train.run` at its GPU defaults,
#  1. cold, once per XLA flag set, each in its own process into its own empty compilation cache:
#     the printed time to the first update, its split (the first row's `time/*` keys) and the
#     steady-state training steps/s of the later updates, so that a flag that compiles faster is
#     seen with what it costs at run time;
#  2. warm: the first flag set again into its cache.
# WARM=0 leaves out the warm run. EVALS=1 has the first flag set's runs evaluate once, at their end (the cold one then waits for
# the evaluator's compile; the warm one loads it beside its second update).
#   OUT=/tmp/out [ROBOT=kangaroo] [FLAGS="default autotune0"] [NUM_ENVS=8192] \
#     [UPDATES=4] [TIMEOUT=240] [EVALS=0] [WARM=1] [SET="env.impl=warp"] \
#     bash benchmarks/compile_gpu.sh
set -u
OUT=${OUT:-/tmp/compile_gpu}
ROBOT=${ROBOT:-kangaroo}
FLAGS=${FLAGS:-"default autotune0"}
NUM_ENVS=${NUM_ENVS:-8192}
UPDATES=${UPDATES:-4}
TIMEOUT=${TIMEOUT:-240}
SET=${SET:-}
EVALS=${EVALS:-0}
WARM=${WARM:-1}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
flags_of() {
  case "$1" in
    default) echo "" ;;
    autotune0) echo "--xla_gpu_autotune_level=0" ;;  # no GEMM / convolution autotuning
    autotune1) echo "--xla_gpu_autotune_level=1" ;;
    notriton) echo "--xla_gpu_enable_triton_gemm=false" ;;
    nocmdbuf) echo "--xla_gpu_enable_command_buffer=" ;;  # no CUDA graphs (loops run op by op)
    *) echo "compile_gpu.sh: unknown flag set $1" >&2; return 1 ;;
  esac
}
sets=()
for s in $SET; do sets+=(--set "$s"); done
first=${FLAGS%% *}
# One run: $1 flag set, $2 cold|warm, $3 evaluations.
run() {
  local flags
  flags=$(flags_of "$1") || exit 1
  echo "== $1 ($2): XLA_FLAGS=$flags"
  XLA_FLAGS="$flags" timeout "$TIMEOUT" python3 -m train.run --robot "$ROBOT" \
    --num-envs "$NUM_ENVS" --num-timesteps $((NUM_ENVS * 16 * UPDATES)) --out "$OUT/run_$1_$2" \
    --overwrite --compile-cache "$OUT/cache_$1" --no-progress --set num_evals="$3" "${sets[@]}" \
    2>&1 | grep "first update"
  python3 - "$OUT/run_$1_$2" "$1" "$2" <<'EOF' | tee -a "$OUT/compile_gpu.md"
import sys
sys.path.insert(0, "benchmarks")
from time_to_success import summarize
r = summarize(sys.argv[1])
print(f"| {sys.argv[2]} | {sys.argv[3]} | {r['first_update_s']:.1f} | {r['setup_s']:.1f} "
      f"({r['setup_backend_s']:.1f} + {r['setup_env_s']:.1f} + {r['setup_ppo_s']:.1f}) | "
      f"{r['init_s']:.1f} | {r['reset_s']:.1f} | {r['rollout_compile_s']:.1f} | "
      f"{r['update_compile_s']:.1f} | {r['steps_per_s']:,.0f} | {r['eval_compile_s']:.1f} |")
EOF
}
rm -rf "$OUT"/cache_* "$OUT"/compile_gpu.md
echo "| flags | cache | first update s | setup s (backend + env + training) | init s | reset s | rollout compile s | update compile s | training steps/s | evaluator compile s |" > "$OUT/compile_gpu.md"
echo "|---|---|---|---|---|---|---|---|---|---|" >> "$OUT/compile_gpu.md"
for f in $FLAGS; do
  if [ "$f" = "$first" ]; then run "$f" cold "$EVALS"; else run "$f" cold 0; fi
done
if [ "$WARM" != 0 ]; then
  run "$first" warm "$EVALS"
fi
du -sh "$OUT/cache_$first"
rm -rf "$OUT"/run_* "$OUT"/cache_*
cat "$OUT/compile_gpu.md"
