#!/usr/bin/env bash
# GPU call 1: env sweep, where the env's time goes, training throughput vs brax.
# Usage (device machine): bash experiments/gpu_bench.sh
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
FINAL=${OUT:-/tmp/out}; OUT=/tmp/stage; mkdir -p "$OUT" "$FINAL"
pack() { tar czf "$FINAL/results.tgz.tmp" -C "$OUT" . && mv "$FINAL/results.tgz.tmp" "$FINAL/results.tgz"; }
(while sleep 15; do pack; done) & PACKER=$!  # a call that runs past its limit still brings back what it has
trap 'kill $PACKER 2>/dev/null; pack' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
B="python3 experiments/bench_env.py --steps 20 --repeats 3"
for args in "--envs 1024 4096 8192 32768 --terrain flat mixed --randomization on --out $OUT/bench_env_on.json" \
            "--envs 8192 32768 --terrain flat mixed --randomization off --out $OUT/bench_env_off.json" \
            "--envs 8192 --terrain flat --randomization on --physics-only --out $OUT/bench_env_physics.json"; do
  $B $args 2>&1 | grep -v -i warp >> "$OUT/bench_env.log"; pack
done
grep -E "^ +[0-9]|^device|only|step," "$OUT/bench_env.log"
pack
timeout 250 python3 experiments/bench_train.py --envs 4096 --steps 24 --iterations 10 --variants none nlm \
  --out "$OUT/bench_train.json" 2>&1 | grep -v -i warp > "$OUT/bench_train.log"
tail -5 "$OUT/bench_train.log"
pack
