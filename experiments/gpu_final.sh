#!/usr/bin/env bash
# A short GPU call: planner benchmark, then the env's full step against physics alone at 8192 robots.
# Usage (device machine): bash experiments/gpu_final.sh
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
FINAL=${OUT:-/tmp/out}; OUT=/tmp/stage; mkdir -p "$OUT" "$FINAL"
pack() { tar czf "$FINAL/results.tgz.tmp" -C "$OUT" . && mv "$FINAL/results.tgz.tmp" "$FINAL/results.tgz"; }
(while sleep 15; do pack; done) & PACKER=$!  # a call that runs past its limit still brings back what it has
trap 'kill $PACKER 2>/dev/null; pack' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
XLA_FLAGS= python3 experiments/bench_planner.py --batches 1 64 1024 4096 --precision highest default --unroll --repeats 20 \
  --out "$OUT/bench_planner.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner.log"; tail -11 "$OUT/bench_planner.log"; pack
B="python3 experiments/bench_env.py --steps 20 --repeats 3 --terrain flat --randomization on"
$B --envs 8192 --physics-only --out "$OUT/bench_env_physics.json" 2>&1 | grep -v -i warp > "$OUT/bench_env.log"; pack
$B --envs 8192 32768 --out "$OUT/bench_env_full.json" 2>&1 | grep -v -i warp >> "$OUT/bench_env.log"; pack
grep -E "^ +[0-9]|only|step," "$OUT/bench_env.log"
