#!/usr/bin/env bash
# GPU call 3: training throughput of piploco (no model, NLM) and brax's ppo.train on the same env.
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
python3 experiments/bench_train.py --envs 4096 --steps 24 --iterations 10 --variants none nlm \
  --out "$OUT/bench_train.json" 2>&1 | grep -v -i warp | tee "$OUT/bench_train.log" | tail -8
