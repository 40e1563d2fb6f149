#!/usr/bin/env bash
# GPU benchmarks, by stage: planner (bench_planner), env (bench_env sweep and the physics-only
# split), train (bench_train: piploco none/nlm against brax ppo.train), profile (experiments/profile.py:
# top ops and the split by scope of env.step at 8192 robots, a paper-preset NLM iteration, one plan).
# flags (bench_planner at batch 1 under XLA flag sets).
# Usage (device machine): bash experiments/gpu_bench.sh [profile] [planner] [flags] [env] [train]
TAG=bench_${1:-all}; source experiments/gpu_common.sh
for stage in "$@"; do case $stage in
profile)
  timeout ${PROFILE_T:-240} python3 experiments/profile.py ${PROFILE_ARGS:-} --out "$OUT/profile.json" 2>&1 | grep -v -i warp > "$OUT/profile.log"
  grep -E "^==|by scope" "$OUT/profile.log"; pack ;;
planner)
  # PLANNER_ARGS / PLANNER_T shorten the run for a call that also trains. The allocator may take 95 %
  # of the card (--max-fleet fits the largest fleet into what is free).
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 timeout ${PLANNER_T:-240} python3 experiments/bench_planner.py ${PLANNER_ARGS:---batches 1 64 256 1024 4096 \
    --precision default highest bfloat16 --other-batches 1 4096 --unroll --max-fleet} --repeats 20 --out "$OUT/bench_planner.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner.log"
  tail -12 "$OUT/bench_planner.log"; pack
  # Batch-1 latency with XLA's CUDA-graph command buffers extended to loops.
  [ "${CMDBUF:-1}" = 1 ] && XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL timeout 90 python3 experiments/bench_planner.py \
    --batches 1 --precision default --unroll --unroll-batches 1 --no-precision-error --repeats 20 \
    --out "$OUT/bench_planner_cmdbuf.json" 2>&1 | grep -v -i warp > "$OUT/bench_planner_cmdbuf.log"
  tail -4 "$OUT/bench_planner_cmdbuf.log"; pack ;;
flags)
  # Issue 15's batch-1 latency under XLA flag sets, one process each (XLA reads XLA_FLAGS once, at start;
  # each JSON records its set). PLANNER_FLAGS="NAME=FLAGS;NAME=FLAGS..." replaces the default sets: Triton
  # GEMMs allowed for every matmul (a Triton GEMM can take the ELU into its epilogue, one kernel where
  # cuBLAS needs two, where XLA picks it) and CUDA-graph command buffers over the loops, from one kernel
  # up. A flag this XLA lacks fails its row only.
  CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
  IFS=';' read -ra SETS <<< "${PLANNER_FLAGS:-base=;triton=--xla_gpu_triton_gemm_any=true;cmdbuf=$CB;triton_cmdbuf=--xla_gpu_triton_gemm_any=true $CB}"
  for e in "${SETS[@]}"; do
    n=${e%%=*}; f=${e#*=}; echo "== $n: XLA_FLAGS='$f'"
    XLA_FLAGS="$f" timeout ${FLAGS_T:-110} python3 experiments/bench_planner.py --batches 1 --precision default \
      --unroll --unroll-batches 1 --no-precision-error --repeats 20 --out "$OUT/bench_planner_flags_$n.json" 2>&1 \
      | grep -v -i warp > "$OUT/bench_planner_flags_$n.log"
    tail -5 "$OUT/bench_planner_flags_$n.log"; pack
  done ;;
env)
  # ENV_N runs only the first N configurations (a short call).
  B="timeout 120 python3 experiments/bench_env.py --steps 20 --repeats 3"; i=0
  for args in "--envs 8192 --terrain flat mixed --randomization on --out $OUT/bench_env_8k.json" \
              "--envs 8192 --terrain mixed --randomization on --collision full --out $OUT/bench_env_full_collision.json" \
              "--envs 8192 --terrain flat --randomization on --physics-only --out $OUT/bench_env_physics.json" \
              "--envs 8192 --terrain flat mixed --randomization on --no-frictionloss --out $OUT/bench_env_nofl.json" \
              "--envs 8192 --terrain flat --randomization on --solver-iterations 2 --out $OUT/bench_env_solver2.json" \
              "--envs 1024 4096 32768 --terrain flat mixed --randomization on --out $OUT/bench_env_sweep.json" \
              "--envs 8192 32768 --terrain flat mixed --randomization off --out $OUT/bench_env_off.json"; do
    i=$((i + 1)); [ "$i" -gt "${ENV_N:-9}" ] && break
    $B $args 2>&1 | grep -v -i warp >> "$OUT/bench_env.log"; pack
  done
  grep -E "^ +(feet|full) |only|step," "$OUT/bench_env.log" ;;
train)
  # brax's rollout (24 steps) unless TRAIN_ARGS names its own --steps (then the recorded command has one)
  STEPS="--steps 24"; [[ " ${TRAIN_ARGS:-} " == *" --steps "* ]] && STEPS=""
  timeout ${TRAIN_T:-250} python3 experiments/bench_train.py --envs 4096 $STEPS ${TRAIN_ARGS:---iterations 10 --variants none nlm} \
    --out "$OUT/bench_train.json" 2>&1 | grep -v -i warp > "$OUT/bench_train.log"
  tail -6 "$OUT/bench_train.log"; pack ;;
esac; done
