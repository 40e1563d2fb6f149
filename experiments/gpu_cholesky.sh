#!/usr/bin/env bash
# Issue 14: MJX's small factorizations by `piploco.small_linalg`'s Triton kernels (EnvConfig.cholesky
# 'unrolled', 'rows') against cuSOLVER's batched routines ('xla'), each comparison in one run on one card:
#   1. bench_cholesky.py: the kernels' agreement with cuSOLVER on the Go1's 18 x 18 matrices, their time
#      per call at 8192 and 32768 matrices (each --kernels setting), and 8192 robots stepped every way;
#   2. PROBE=1: the unrolled kernels' compile at n = 18 with ptxas at -O0
#      (--xla_gpu_disable_gpuasm_optimizations), no compilation cache: against the same compile at -O3 in
#      step 1, whether ptxas is where their compile time goes;
#   3. bench_env.py at 8192 robots (flat, mixed) and 32768 (flat), randomization on, every MODES;
#   4. TRAIN=1: bench_train.py (brax ppo.train on the first TRAIN_MODES env, piploco none and NLM on each).
# Usage (device machine): bash experiments/gpu_cholesky.sh [TRAIN=1 ENV=0 CHOL=0 PROBE=1 in the environment]
#   CHOL_ARGS: bench_cholesky.py's flags, e.g. "--batches --sizes 6 12 18 --env-envs 0" (the kernels'
#   compile time against their size only: session 67's open question, where their compile time goes)
#   MODES: the env's EnvConfig.cholesky values (default "xla unrolled rows"); TRAIN_MODES likewise
#   (default "rows xla")
TAG=cholesky; source experiments/gpu_common.sh
if [ "${CHOL:-1}" = 1 ]; then
  timeout ${CHOL_T:-200} python3 experiments/bench_cholesky.py ${CHOL_ARGS:-} --out "$OUT/bench_cholesky.json" 2>&1 \
    | grep -v -i warp > "$OUT/bench_cholesky.log"
  tail -12 "$OUT/bench_cholesky.log"; pack
fi
if [ "${PROBE:-0}" = 1 ]; then
  XLA_FLAGS=--xla_gpu_disable_gpuasm_optimizations=true JAX_ENABLE_COMPILATION_CACHE=false timeout ${PROBE_T:-150} \
    python3 experiments/bench_cholesky.py --batches --sizes 18 --kernels unrolled:64:2 --env-envs 0 \
    --out "$OUT/bench_cholesky_ptxas_O0.json" 2>&1 | grep -v -i warp > "$OUT/bench_cholesky_ptxas_O0.log"
  tail -3 "$OUT/bench_cholesky_ptxas_O0.log"; pack
fi
if [ "${ENV:-1}" = 1 ]; then
  B="python3 experiments/bench_env.py --steps 20 --repeats 3 --randomization on --cholesky ${MODES:-xla unrolled rows}"
  timeout ${ENV_T:-200} $B --envs 8192 --terrain ${ENV_TERRAIN:-flat mixed} --out "$OUT/bench_env_8k.json" 2>&1 \
    | grep -v -i warp > "$OUT/bench_env.log"; pack
  if [ "${ENV32:-1}" = 1 ]; then
    timeout ${ENV32_T:-110} $B --envs 32768 --terrain flat --out "$OUT/bench_env_32k.json" 2>&1 \
      | grep -v -i warp >> "$OUT/bench_env.log"; pack
  fi
  grep -E "^ +feet " "$OUT/bench_env.log"
fi
if [ "${TRAIN:-0}" = 1 ]; then
  timeout ${TRAIN_T:-330} python3 experiments/bench_train.py --envs 4096 --steps 24 --iterations 10 \
    --variants ${TRAIN_VARIANTS:-none nlm} --cholesky ${TRAIN_MODES:-rows xla} --out "$OUT/bench_train.json" 2>&1 \
    | grep -v -i warp > "$OUT/bench_train.log"
  tail -8 "$OUT/bench_train.log"; pack
fi
