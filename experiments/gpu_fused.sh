#!/usr/bin/env bash
# Issue 15's fused MLP kernels on the GPU, one call: (1) bench_fused_mlp.py, the planner's dreamed
# step alone (60 dependent steps of the cloned policy and the dynamics + reward networks, 1 and 256
# robots; XLA against the Pallas kernels at row tiles 16 / 64, matmul blocks 64 / 128 / 256 and the
# default or 8 warps, float32 and bfloat16; session 57 ran tiles 16 / 64 at block 64 only); (2) if a
# fused row came back, bench_planner.py at fleet size (batch 1024, default precision and bfloat16, tile 64,
# the one setting session 57's chain found level with XLA), first actions compared (max |a_pallas -
# a_xla| per precision, same keys); if none did, the NLM training benchmark in float32 and bfloat16 instead
# (issue 14's missing GPU timing of model.compute_dtype).
# FUSED_ARGS / FUSED_T, PLANNER_ARGS / PLANNER_T and TRAIN_ARGS / TRAIN_T shorten any of them.
# Usage (device machine): bash experiments/gpu_fused.sh
TAG=fused; source experiments/gpu_common.sh
# grep -w: the fused benchmark's rows have a "warps" column, which the other scripts' `grep -v -i warp` would drop.
timeout ${FUSED_T:-300} python3 experiments/bench_fused_mlp.py ${FUSED_ARGS:---tiles 16 64 --blocks 64 128 256 --warps 0 8 --repeats 10} \
  --out "$OUT/bench_fused_mlp.json" 2>&1 | grep -v -i -w warp > "$OUT/bench_fused_mlp.log"
tail -16 "$OUT/bench_fused_mlp.log"; pack
if grep -q '"pallas"' "$OUT/bench_fused_mlp.json" 2>/dev/null; then
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 timeout ${PLANNER_T:-240} python3 experiments/bench_planner.py ${PLANNER_ARGS:---batches 1024 \
    --precision default bfloat16 --fused-batches 1024 --fused-rows 64 --no-precision-error} --repeats 20 \
    --out "$OUT/bench_planner_fused.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner_fused.log"
  tail -14 "$OUT/bench_planner_fused.log"
else
  grep -B2 -A12 -i "error" "$OUT/bench_fused_mlp.log" | head -60
  timeout ${TRAIN_T:-250} python3 experiments/bench_train.py --envs 4096 ${TRAIN_ARGS:---steps 100 --iterations 4 \
    --variants nlm --model-dtype float32 bfloat16 --no-brax} --out "$OUT/bench_train_dtype.json" 2>&1 | grep -v -i warp > "$OUT/bench_train_dtype.log"
  tail -6 "$OUT/bench_train_dtype.log"
fi
pack
