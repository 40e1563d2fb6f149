#!/usr/bin/env bash
# GPU call 1: env sweep, where the env's time goes, planner benchmark. Usage: bash experiments/gpu_bench.sh
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
B="python3 experiments/bench_env.py --steps 20 --repeats 3"
{
  $B --envs 1024 4096 8192 32768 --terrain flat mixed --randomization on --out "$OUT/bench_env_on.json"
  $B --envs 1024 4096 8192 32768 --terrain flat mixed --randomization off --out "$OUT/bench_env_off.json"
  $B --envs 8192 --terrain flat --randomization on --physics-only --out "$OUT/bench_env_physics.json"
  $B --envs 8192 --terrain flat --randomization on --solver-iterations 2 --out "$OUT/bench_env_iter2.json"
} 2>&1 | grep -v -i warp | tee "$OUT/bench_env.log" | grep -E "^ +[0-9]|^device|only|step,"
python3 experiments/bench_planner.py --repeats 20 --sweep --out "$OUT/bench_planner.json" 2>&1 | grep -v -i warp \
  | tee "$OUT/bench_planner.log" | tail -28
