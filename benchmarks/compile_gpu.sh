#!/usr/bin/env bash
# Compile time on one GPU (docs/results.md, "Training: time to the first update"):
#  1. XLA flag sets against each other: `benchmarks/train_throughput.py` per set, each in its own
#     process with no persistent cache, prints the env's and the training step's compile time
#     beside the steady-state throughput, so that a flag that compiles faster is seen with what it
#     costs at run time;
#  2. `python -m train.run` at its GPU defaults twice into one fresh compilation cache: the
#     printed time to the first update, cold and warm.
#   OUT=/tmp/out [ROBOT=kangaroo] [FLAGS="default parallel autotune0"] [NUM_ENVS=8192] \
#     [TIMEOUT=200] bash benchmarks/compile_gpu.sh
set -u
OUT=${OUT:-/tmp/compile_gpu}
ROBOT=${ROBOT:-kangaroo}
FLAGS=${FLAGS:-"default parallel autotune0"}
NUM_ENVS=${NUM_ENVS:-8192}
TIMEOUT=${TIMEOUT:-200}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
quiet() { grep -v "Failed to import"; }
flags_of() {
  case "$1" in
    default) echo "" ;;
    # LLVM's code generation split over the host's cores (off by default in XLA)
    parallel) echo "--xla_gpu_enable_llvm_module_compilation_parallelism=true" ;;
    autotune0) echo "--xla_gpu_autotune_level=0" ;;  # no GEMM / convolution autotuning
    autotune1) echo "--xla_gpu_autotune_level=1" ;;
    notriton) echo "--xla_gpu_enable_triton_gemm=false" ;;
    *) echo "compile_gpu.sh: unknown flag set $1" >&2; return 1 ;;
  esac
}
for f in $FLAGS; do
  flags=$(flags_of "$f") || exit 1
  echo "== XLA_FLAGS=$flags"
  XLA_FLAGS="$flags" timeout "$TIMEOUT" python3 benchmarks/train_throughput.py --robot "$ROBOT" \
    --num-envs "$NUM_ENVS" --updates 3 --out "$OUT/throughput_$f.md" 2>&1 | quiet | tail -3
done
cache="$OUT/cache"
rm -rf "$cache"
for run in cold warm; do
  echo "== train.run, $run cache"
  timeout "$TIMEOUT" python3 -m train.run --robot "$ROBOT" --num-envs "$NUM_ENVS" \
    --num-timesteps $((NUM_ENVS * 32)) --out "$OUT/run" --overwrite --compile-cache "$cache" \
    2>&1 | quiet | grep "first update"
done
du -sh "$cache"
rm -rf "$OUT/run" "$cache"
