#!/usr/bin/env bash
# Issue 14's cheaper solve, one GPU call: the env's throughput at 8192 robots with the default 4
# Newton iterations (flat, mixed: the same run's baseline), 2 (flat) and 1 (flat, mixed; MuJoCo
# Playground's Go1 uses 1), and at 32768 robots (flat) with 1; then bench_train.py (brax ppo.train,
# piploco none and NLM on the same env) with 1. A policy trained with 1 is judged on the full model
# by `piploco.evaluate --sim2sim` (its default C model has the full physics); the equal-budget A/B,
# three runs side by side on one card, the next call on the warm machine:
#   RUNS="full=nlm;it2=nlm --env.solver-iterations 2;it1=nlm --env.solver-iterations 1" XC=0 \
#     bash experiments/gpu_train.sh - --num-iterations 100 --time-limit-s 480 --env.barrier-relax 5
# (the barrier relaxed in all three: with 1 iteration its pure exponential wrecked a CPU run, docs/env.md)
# then, on any machine, for each returned NAME_policy.tgz:
#   python -m piploco.evaluate RUN --num-envs 128 --seconds 10 --randomization off --sim2sim --sim2sim-episodes 8
# Session 55 ran all of the above (experiments/results/s55_solver; docs/benchmarks.md "Session 55"): from
# scratch, 100-140 iterations are too early to decide. The next A/B starts both arms from the bundled,
# converged policy (two side by side, ~350 s on an H200; then evaluate each as above but with
# --sim2sim-episodes 32: 8 C episodes moved lin RMSE by 0.03-0.07 between evaluation seeds; and
# `python experiments/solver_ab.py FOLDER` tabulates them):
#   RUNS="ft4=nlm --init-from pretrained;ft1=nlm --init-from pretrained --env.solver-iterations 1" XC=0 \
#     bash experiments/gpu_train.sh - --num-iterations 100 --time-limit-s 480 --env.barrier-relax 5
# Session 63 ran it (90 iterations; experiments/results/s63_h200, docs/benchmarks.md "Session 63"): ft1
# transferred on flat ground, but side by side ft4 ran at a fraction of its speed and was killed before a
# checkpoint. Run each arm in its own call (RUNS with one entry). Session 64 ran the from-scratch
# 1-iteration run through the 8-minute command with the paper's unrelaxed barrier, alone: it diverged at
# iteration 60 (the barrier term -4.7e11 per step; experiments/results/s64_h200), as did its twin with
# --ppo.normalize-dreams --ppo.max-kl 0.05 (at 20), so training now refuses 1 iteration unrelaxed. Session
# 65 ran it relaxed, alone (experiments/results/s65_h200, docs/benchmarks.md "Session 65"):
#   TRAIN_T=540 XC=0 EVAL=1 SIM2SIM=0 EVAL_ENVS=1024 EVAL_S=10 EVAL_FLAGS="--solver-iterations 4" \
#     RUNS="it1r=nlm --env.solver-iterations 1 --env.barrier-relax 5" bash experiments/gpu_train.sh - --time-limit-s 465
# It stayed finite (340 iterations) and transferred on flat ground, but on the training terrain its lin RMSE
# on the full C model was 0.12 behind the bundled policy's. The next calls, each alone: the equal-time
# control, whose policy item must come back for the same CPU evaluations (RUNS="d4=nlm", the same
# command without EVAL_FLAGS), and a second seed (RUNS="it1r_s1=nlm --seed 1 --env.solver-iterations 1
# --env.barrier-relax 5").
# TRAIN_SOLVER: the training benchmark's Newton iterations (default 1); SOLVER_TRAIN_T its limit (s).
# STRIDE=1 then also times NLM's dynamics stride 1 and 5 at the paper rollout (100 steps).
# Usage (device machine): bash experiments/gpu_solver.sh
TAG=solver; source experiments/gpu_common.sh
B="timeout 100 python3 experiments/bench_env.py --steps 20 --repeats 3 --randomization on"
for args in "--envs 8192 --terrain flat mixed --solver-iterations 4 --out $OUT/bench_env_s4.json" \
            "--envs 8192 --terrain flat --solver-iterations 2 --out $OUT/bench_env_s2.json" \
            "--envs 8192 --terrain flat mixed --solver-iterations 1 --out $OUT/bench_env_s1.json" \
            "--envs 32768 --terrain flat --solver-iterations 1 --out $OUT/bench_env_32k_s1.json"; do
  echo "== bench_env.py $args" >> "$OUT/bench_env.log"
  $B $args 2>&1 | grep -v -i warp >> "$OUT/bench_env.log"; pack
done
grep -E "^==|^ +(feet|full) " "$OUT/bench_env.log"
TS=${TRAIN_SOLVER:-1}
timeout ${SOLVER_TRAIN_T:-230} python3 experiments/bench_train.py --envs 4096 --steps 24 --iterations 10 \
  --variants none nlm --solver-iterations "$TS" --out "$OUT/bench_train_s$TS.json" 2>&1 \
  | grep -v -i warp > "$OUT/bench_train_s$TS.log"
tail -6 "$OUT/bench_train_s$TS.log"; pack
if [ "${STRIDE:-0}" = 1 ]; then
  timeout ${STRIDE_T:-170} python3 experiments/bench_train.py --envs 4096 --steps 100 --iterations 4 --variants nlm \
    --dynamics-stride 1 5 --no-brax --out "$OUT/bench_train_stride.json" 2>&1 | grep -v -i warp > "$OUT/bench_train_stride.log"
  tail -4 "$OUT/bench_train_stride.log"; pack
fi
