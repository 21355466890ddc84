#!/usr/bin/env bash
# MuJoCo Warp against MJX's JAX implementation on one GPU, in one command: the bare physics
# (benchmarks/physics_backends.py) and BOR's training with the env alone beside it
# (benchmarks/train_throughput.py, `--set env.impl=...`), each implementation in turn
# (docs/results.md, "The MuJoCo Warp backend").
#   SITE=.site PARTS=".warp_store/0 .warp_store/1 .warp_store/2" [ROBOT=kangaroo] [ENVS=8192] \
#     [UPDATES=5] OUT=/tmp/out bash benchmarks/warp_gpu.sh
# PARTS are the folders of `benchmarks/warp_wheel.py split` (carried to the machine one per
# command where the file limit asks for it); they are joined and unpacked into SITE first, unless
# warp is importable already.
set -u
OUT=${OUT:-/tmp/warp_gpu}
ROBOT=${ROBOT:-kangaroo}
ENVS=${ENVS:-8192}
UPDATES=${UPDATES:-5}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
if ! python3 -c "import warp" 2>/dev/null; then
  python3 benchmarks/warp_wheel.py install ${PARTS:?set PARTS or install warp-lang} \
    --target "${SITE:?set SITE}" || exit 1
fi
quiet() { grep -v "Failed to import\|^Module \|^Warp \|CUDA Toolkit\|Devices:\|\"cpu\"\|\"cuda:0\"\|Kernel cache"; }
python3 benchmarks/physics_backends.py --robot "$ROBOT" --batch "$ENVS" --steps 100 \
  --out "$OUT/physics.md" 2>&1 | quiet
for impl in jax warp; do
  python3 benchmarks/train_throughput.py --robot "$ROBOT" --num-envs "$ENVS" --updates "$UPDATES" \
    --set env.impl=$impl --out "$OUT/train_$impl.md" 2>&1 | quiet | tail -4
done
