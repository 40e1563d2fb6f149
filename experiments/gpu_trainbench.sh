#!/usr/bin/env bash
# GPU call 3: training throughput of piploco (no model, NLM) and brax's ppo.train on the same env.
source experiments/gpu_common.sh
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
python3 experiments/bench_train.py --envs 4096 --steps 24 --iterations 10 --variants none nlm \
  --out "$OUT/bench_train.json" 2>&1 | grep -v -i warp | tee "$OUT/bench_train.log" | tail -8
