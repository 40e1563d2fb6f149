#!/usr/bin/env bash
# GPU call 1: env sweep, where the env's time goes, training throughput vs brax.
# Usage (device machine): bash experiments/gpu_bench.sh
source experiments/gpu_common.sh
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
