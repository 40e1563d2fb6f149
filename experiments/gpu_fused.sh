#!/usr/bin/env bash
# Issue 15's fused MLP kernels on the GPU, one call:
# (1) bench_fused_mlp.py, the planner's dreamed step alone (60 dependent steps of the cloned policy and
#     the dynamics + reward networks at 1 and 256 robots): XLA against the resident form (the fleet's)
#     and the horizon form (a whole dream of H = 10 steps in one kernel, session 71) at row tiles 16 / 64,
#     64-wide matmul blocks, float32 and bfloat16 (FUSED_ARGS="--forms scratch split ..." adds session
#     57's and session 70's forms; split measured 9.4x slower than XLA for one robot, session 71);
# (2) bench_planner.py, whole plans with the fastest fused setting (form, tile, block) the chain found,
#     beside XLA's in the same process: batch 1 at default precision and in bfloat16 (the 1-robot
#     chains' best in each dtype; looped and unrolled, XLA's too: --fused-unroll --unroll), batch 1024
#     in bfloat16 and at default precision (the 256-robot chains' best in each dtype), each with the
#     fused plan's first actions against XLA's (max |difference|, 64 robots, same keys).
# FUSED_ARGS="... --profile" adds each chain row's kernel runs and device time per step (one more compile a row).
# FUSED_ARGS / FUSED_T, PLANNERS (any of "batch1 batch1_bf16 fleet_bf16 fleet fleet_max_bf16", below) and
# PLANNER_T (each planner process's limit) change them.
# Usage (device machine): bash experiments/gpu_fused.sh
TAG=fused; source experiments/gpu_common.sh
# grep -w: the fused benchmark's rows have a "warps" column, which the other scripts' `grep -v -i warp` would drop.
timeout ${FUSED_T:-300} python3 experiments/bench_fused_mlp.py ${FUSED_ARGS:---forms resident horizon --tiles 16 64 \
  --blocks 64 --repeats 10} --out "$OUT/bench_fused_mlp.json" 2>&1 | grep -v -i -w warp > "$OUT/bench_fused_mlp.log"
tail -34 "$OUT/bench_fused_mlp.log"; pack
best() {  # DTYPE ROBOTS -> bench_planner's fused flags for the chain's fastest fused row ("" if none ran)
  python3 - "$OUT/bench_fused_mlp.json" "$1" "$2" <<'PY'
import json, sys
try:
    rows = json.load(open(sys.argv[1]))["rows"]
except (OSError, ValueError):
    rows = []
rows = [r for r in rows if r["kernel"] == "pallas" and r.get("median_ms") and r["dtype"] == sys.argv[2]
        and r["robots"] == int(sys.argv[3])]
if rows:
    r = min(rows, key=lambda r: r["median_ms"])
    print(f"--fused-rows {r['tile']} --fused-form {r['form']} --fused-block {r['block']} "
          f"--fused-warps {r.get('warps') or 0} --fused-stages {r.get('stages') or 0}")
PY
}
run_planner() {  # NAME BATCH PRECISION DTYPE ROBOTS [MORE bench_planner ARGS]
  local f; f=$(best "$4" "$5"); [ -z "$f" ] && { echo "== $1: no fused $4 row at $5 robots"; return; }
  local name=$1 batch=$2 prec=$3; shift 5
  echo "== $name: batch $batch, $prec, $f $*"
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 timeout ${PLANNER_T:-110} python3 experiments/bench_planner.py --batches "$batch" \
    --precision "$prec" --fused-batches "$batch" $f --no-precision-error --repeats 20 "$@" \
    --out "$OUT/bench_planner_$name.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner_$name.log"
  tail -5 "$OUT/bench_planner_$name.log"; pack
}
# PLANNERS: which to run (default the first four; "none": the chain alone). fleet_max_bf16 (not by
# default: minutes): the largest bfloat16 fleet on the fused kernels that fits the card (--max-fleet
# --fleet-fused), timed.
for p in ${PLANNERS:-batch1 batch1_bf16 fleet_bf16 fleet}; do case $p in
  batch1) run_planner batch1 1 default float32 1 --fused-unroll --unroll --unroll-batches 1 ;;
  batch1_bf16) run_planner batch1_bf16 1 bfloat16 bfloat16 1 --fused-unroll --unroll --unroll-batches 1 ;;
  fleet_bf16) run_planner fleet_bf16 1024 bfloat16 bfloat16 256 ;;
  fleet) run_planner fleet 1024 default float32 256 ;;
  fleet_max_bf16) run_planner fleet_max_bf16 1024 bfloat16 bfloat16 256 --max-fleet --fleet-fused ;;
esac; done
