#!/usr/bin/env bash
# A short GPU call: planner benchmark, then the env's full step against physics alone at 8192 robots.
# Usage (device machine): bash experiments/gpu_final.sh
source experiments/gpu_common.sh
XLA_FLAGS= python3 experiments/bench_planner.py --batches 1 64 1024 4096 --precision highest default --unroll --repeats 20 \
  --out "$OUT/bench_planner.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner.log"; tail -11 "$OUT/bench_planner.log"; pack
B="python3 experiments/bench_env.py --steps 20 --repeats 3 --terrain flat --randomization on"
$B --envs 8192 --physics-only --out "$OUT/bench_env_physics.json" 2>&1 | grep -v -i warp > "$OUT/bench_env.log"; pack
$B --envs 8192 32768 --out "$OUT/bench_env_full.json" 2>&1 | grep -v -i warp >> "$OUT/bench_env.log"; pack
grep -E "^ +[0-9]|only|step," "$OUT/bench_env.log"
