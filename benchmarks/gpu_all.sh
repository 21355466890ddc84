#!/usr/bin/env bash
# One GPU session's benchmarks: planner, WBC, env. Tables go to $OUT (default ./bench_out).
set -u
OUT=${OUT:-bench_out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
timeout ${T_PLANNER:-150} python3 benchmarks/planner.py --robot h1_2 --batch 1,1024,16384 --out "$OUT/planner.md" 2>&1 | grep -v warp | tail -15
timeout ${T_WBC:-200} python3 benchmarks/wbc.py --robots ${WBC_ROBOTS:-h1_2,kangaroo,bruce} --batches 1,1024,4096,16384 --states ${WBC_STATES:-300} --no-piqp --out "$OUT/wbc.md" 2>&1 | grep -v warp | tail -25
timeout ${T_ENV:-220} python3 benchmarks/env.py --robots ${ENV_ROBOTS:-h1_2} --batches ${ENV_BATCHES:-1024,4096,16384} --out "$OUT/env.md" 2>&1 | grep -v warp | tail -10
