#!/usr/bin/env bash
# One GPU session: install carried wheels, benchmark the env, train the paper preset for a while.
# Usage (device machine): bash experiments/gpu_session.sh TRAIN_SECONDS
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
python3 experiments/bench_env.py --envs 8192 --terrain flat mixed --randomization on --out "$OUT/bench_env_8192.json" 2>&1 | grep -v warp | tee "$OUT/bench_env.log"
python3 -m piploco.train --preset paper --time-limit-s "${1:-240}" --checkpoint-every 50 --no-progress \
  --run-dir "$OUT/paper" 2>&1 | grep -v warp | tail -40 | tee "$OUT/train.log"
rm -rf "$OUT/paper/checkpoints" "$OUT/paper/tb"
