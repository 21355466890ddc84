# Sourced by the GPU scripts: `side_by_side FUNCTION ROBOT...` runs `FUNCTION ROBOT` for every
# robot at once on the one GPU, each with its share of device memory (so that their compiles
# overlap), logging to $OUT/train_ROBOT.log, and waits for all of them.
side_by_side() {
  local fn=$1
  shift
  local share
  share=$(python3 -c "print(round(0.9 / $#, 3))")
  for r in "$@"; do
    (XLA_PYTHON_CLIENT_MEM_FRACTION=$share "$fn" "$r" > "$OUT/train_$r.log" 2>&1) &
  done
  wait
}
