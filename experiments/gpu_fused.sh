#!/usr/bin/env bash
# Issue 15's fused MLP kernels on the GPU, one call: (1) bench_fused_mlp.py, the per-step networks
# alone (one robot's 544 rows and 256 robots' 139,264; XLA against the Pallas kernel at row tiles
# 16 / 64 / 128, float32 and bfloat16): the Triton compile and the kernel's speed first, in 150 s at
# most; (2) bench_planner.py, the whole plan with kernel='pallas' against XLA's in the same run,
# first actions compared (max |a_pallas - a_xla| per precision, same keys).
# FUSED_ARGS / FUSED_T and PLANNER_ARGS / PLANNER_T shorten either.
# Usage (device machine): bash experiments/gpu_fused.sh
TAG=fused; source experiments/gpu_common.sh
timeout ${FUSED_T:-150} python3 experiments/bench_fused_mlp.py ${FUSED_ARGS:---repeats 50} \
  --out "$OUT/bench_fused_mlp.json" 2>&1 | grep -v -i warp > "$OUT/bench_fused_mlp.log"
tail -16 "$OUT/bench_fused_mlp.log"; pack
XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 timeout ${PLANNER_T:-300} python3 experiments/bench_planner.py ${PLANNER_ARGS:---batches 1 256 1024 \
  --precision default bfloat16 --fused-batches 1 256 1024 --fused-rows 16 64 --fused-unroll --no-precision-error} --repeats 20 \
  --out "$OUT/bench_planner_fused.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner_fused.log"
tail -24 "$OUT/bench_planner_fused.log"; pack
