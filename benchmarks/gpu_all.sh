#!/usr/bin/env bash
# GPU benchmarks and training runs, one PART per invocation (each under a timeout: T_WBC, T_ENV,
# T_RUN, 400-540 s by default). Tables, logs and metrics go to $OUT (default ./bench_out).
#   PART=qp       WBC QP throughput and float32 error (benchmarks/wbc.py) at batches 1024/4096/16384
#                 for SOLVERS (default pallas,qpax,dense), WBC_ROBOTS and WBC_STATES
#   PART=env      env throughput (benchmarks/env.py), H1-2 at 4096 envs, QP solver SOLVER (pallas)
#   PART=env_all  env throughput of the three robots at 1024/4096/16384 envs (ENV_ROBOTS,
#                 ENV_BATCHES override them)
#   PART=bor | il | resrl   train.run on Kangaroo, 512 envs, STEPS (3M) control steps, EVALS
#                 evaluations, EXTRA more train.run flags; copies metrics, config and exports
#   PART=bor_long BOR to STEPS (20M) steps in several runs: each run resumes from
#                 .ckpt/bor_long.tgz (and JAX's compilation cache from .ckpt/jaxcache.tgz) when
#                 present, trains until T_RUN, and writes the newest checkpoint to
#                 $OUT/bor_long.tgz; copy that file (and jaxcache.tgz) to .ckpt/ to continue.
# CONTACT=points|wrench and ITERS=N override the robots' defaults for PART=qp / env / env_all
# (wrench with 14 interior point iterations on flat feet, points with 18 on Bruce's line feet).
# Measured figures and the exact commands behind them: docs/results.md.
set -u
OUT=${OUT:-bench_out}; mkdir -p "$OUT"
PART=${PART:-qp}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
case "$PART" in
  qp)
    timeout ${T_WBC:-400} python3 benchmarks/wbc.py --robots ${WBC_ROBOTS:-h1_2,kangaroo,bruce} \
      --batches 1024,4096,16384 --states ${WBC_STATES:-300} --no-piqp --repeats 5 \
      --solver ${SOLVERS:-pallas,qpax,dense} ${ITERS:+--iterations $ITERS} \
      ${CONTACT:+--contact-model $CONTACT} --out "$OUT/wbc.md" 2>&1 | tee "$OUT/wbc.log" | grep "^|\|Device\|rror" ;;
  env|env_all)  # env: H1-2 at 4096 envs; env_all: the three robots at 1024/4096/16384 envs
    if [ "$PART" = env ]; then robots=h1_2; batches=4096; else robots=h1_2,kangaroo,bruce; batches=1024,4096,16384; fi
    timeout ${T_ENV:-540} python3 benchmarks/env.py --robots ${ENV_ROBOTS:-$robots} \
      --batches ${ENV_BATCHES:-$batches} --repeats 3 --solver ${SOLVER:-pallas} ${ITERS:+--iterations $ITERS} \
      ${CONTACT:+--contact-model $CONTACT} \
      --out "$OUT/$PART.md" 2>&1 | tee "$OUT/$PART.log" | grep "^|\|Device\|rror" ;;
  bor|il|resrl)
    # Runs under /tmp (checkpoints are large); metrics, config and export are copied to $OUT.
    timeout ${T_RUN:-540} python3 -m train.run --robot kangaroo --method "$PART" --num-envs 512 \
      --num-timesteps ${STEPS:-3000000} --out "/tmp/runs/$PART" --overwrite --set num_evals=${EVALS:-2} \
      --set checkpoint_every=${CKPT:-46} \
      ${EXTRA:-} > "$OUT/$PART.log" 2>&1
    mkdir -p "$OUT/$PART"
    cp "/tmp/runs/$PART/metrics.jsonl" "/tmp/runs/$PART/config.json" "$OUT/$PART/"
    cp -r "/tmp/runs/$PART/export" "$OUT/$PART/" 2>/dev/null
    # The newest KEEP_EXPORTS (default 3) checkpoints' policies (~4 MB each): evaluate them
    # afterwards with `python -m train.evaluate --checkpoint DIR/exports/<step>`.
    # The final one is export/ already, unless the run was cut short.
    (cd "/tmp/runs/$PART" && ls exports | sort -n | { if [ -d export ]; then head -n -1; else cat; fi; } \
      | tail -${KEEP_EXPORTS:-3} | sed 's|^|exports/|' | xargs -r tar czf "$OUT/$PART/exports.tgz")
    grep "eval@" "$OUT/$PART.log" | cut -c1-60,200-400; tail -2 "$OUT/$PART.log" | cut -c1-300 ;;
  bor_long)
    RUN=/tmp/runs/bor_long; RESUME=--overwrite
    if [ -f .ckpt/bor_long.tgz ]; then
      mkdir -p "$RUN" && tar xzf .ckpt/bor_long.tgz -C "$RUN" && RESUME=--resume
    fi
    # JAX's persistent compilation cache is restored too (.ckpt/jaxcache.tgz), so that a resumed
    # run skips most of the ~2 minutes of compiling the training step and the evaluator.
    export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache; mkdir -p /tmp/jaxcache
    [ -f .ckpt/jaxcache.tgz ] && tar xzf .ckpt/jaxcache.tgz -C /tmp/jaxcache
    timeout ${T_RUN:-540} python3 -m train.run --robot kangaroo --method bor --num-envs 512 \
      --num-timesteps ${STEPS:-20000000} --out "$RUN" $RESUME --set num_evals=${EVALS:-9} \
      --set checkpoint_every=${CKPT:-25} ${EXTRA:-} > "$OUT/bor_long.log" 2>&1
    last=$(ls "$RUN/checkpoints" | grep -E '^[0-9]+$' | sort -n | tail -1)
    (cd "$RUN" && tar czf "$OUT/bor_long.tgz" config.json metrics.jsonl "checkpoints/$last")
    (cd /tmp/jaxcache && tar czf /tmp/jaxcache.tgz . && ls -l /tmp/jaxcache.tgz \
      && [ $(stat -c %s /tmp/jaxcache.tgz) -lt 16000000 ] && cp /tmp/jaxcache.tgz "$OUT/")
    ls -l "$OUT/bor_long.tgz"
    cp "$RUN/metrics.jsonl" "$OUT/bor_long_metrics.jsonl"
    [ -d "$RUN/export" ] && cp "$RUN/export/params.msgpack" "$OUT/bor_long_params.msgpack" \
      && cp "$RUN/export/config.json" "$OUT/bor_long_export_config.json"
    grep "eval@\|resumed" "$OUT/bor_long.log" | cut -c1-60,200-400; tail -1 "$OUT/bor_long.log" | cut -c1-300 ;;
  *) echo "unknown PART=$PART" >&2; exit 2 ;;
esac
