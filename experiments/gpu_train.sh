#!/usr/bin/env bash
# One GPU call: train the paper preset with one or more internal-model variants (several run side by
# side on the one GPU, same seed and overrides: the equal-budget comparison), then, where NLM is
# among them, run the extreme-command experiment (the planner needs the GPU). Each run's latest
# policy (params + normalizers, config, summary, history) comes back as NAME_policy.tgz for
# `piploco.evaluate` anywhere. EVAL=1 also runs piploco.evaluate (flat, MJX + sim2sim; SIM2SIM=0: MJX
# only) here, EVAL_FLAGS adding piploco.evaluate flags (e.g. "--solver-iterations 4": MJX under the
# default physics for a run trained with another solve); XC=0
# skips the extreme-command run (gpu_planner.sh runs the closed-loop experiments). TRAIN_T: the hard
# limit per training process (s, default 540; pass --time-limit-s below it so the run ends on a saved
# checkpoint). RESUME=1: a variant whose runs/VARIANT already holds a checkpoint continues it
# (--resume): runs/ is git-ignored, so it survives from one call to the next on a machine still warm
# (queue the next call at once); on a fresh machine the run starts from iteration 0, and says so.
# RUNS="NAME=VARIANT [piploco.train flags];NAME=...": named runs instead of the VARIANTS argument (each
# in runs/NAME, its files named NAME), e.g. an equal-budget A/B of one variant:
#   RUNS="nlm=nlm;nlm_s5=nlm --model.dynamics-stride 5" bash experiments/gpu_train.sh - --time-limit-s 450
# Usage (device machine): bash experiments/gpu_train.sh "VARIANT [VARIANT...]" [piploco.train overrides...]
#   e.g. bash experiments/gpu_train.sh "nlm himloco" --num-iterations 350
VARIANTS=$1; shift
if [ -n "${RUNS:-}" ]; then IFS=';' read -ra ENTRIES <<< "$RUNS"; else ENTRIES=(); for V in $VARIANTS; do ENTRIES+=("$V=$V"); done; fi
NAMES=(); KINDS=(); FLAGS=()
for e in "${ENTRIES[@]}"; do
  n=${e%%=*}; rest=${e#*=}; k=${rest%% *}; f=""; [[ "$rest" == *" "* ]] && f=${rest#* }
  [[ "$e" == *=* && "$n" =~ ^[A-Za-z0-9._-]+$ && -n "$k" ]] || { echo "RUNS: NAME=VARIANT [FLAGS] entries (NAME of letters, digits, '.', '_', '-'), got '$e'"; exit 2; }
  [[ " ${NAMES[*]} " != *" $n "* ]] || { echo "RUNS: the name '$n' twice"; exit 2; }
  NAMES+=("$n"); KINDS+=("$k"); FLAGS+=("$f")
done
[ ${#NAMES[@]} -ge 1 ] || { echo "usage: bash experiments/gpu_train.sh \"VARIANT [VARIANT...]\" [overrides...] (or RUNS=...)"; exit 2; }
TAG=train; source experiments/gpu_common.sh
N=${#NAMES[@]}
[ "$N" -gt 1 ] && export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $N, 2))")
PIDS=()
for i in "${!NAMES[@]}"; do
  V=${NAMES[$i]}; CONT=()
  if [ "${RESUME:-0}" = 1 ] && [ -n "$(ls "runs/$V/checkpoints" 2>/dev/null)" ]; then
    CONT=(--resume); echo "$V: resuming runs/$V at iteration $(ls "runs/$V/checkpoints" | sort -n | tail -1)"
  elif [ "${RESUME:-0}" = 1 ]; then
    echo "$V: RESUME=1 but runs/$V holds no checkpoint (a fresh machine?): starting at iteration 0"
  fi
  timeout "${TRAIN_T:-540}" python3 -m piploco.train --preset paper --model.variant "${KINDS[$i]}" --run-dir "runs/$V" \
    --checkpoint-every 250 --log-every 10 --no-progress --no-tensorboard "${CONT[@]}" ${FLAGS[$i]} "$@" > "$OUT/train_$V.log" 2>&1 &
  PIDS+=($!)
done
wait "${PIDS[@]}"  # not a bare wait: the packer runs in the background too
unset XLA_PYTHON_CLIENT_MEM_FRACTION
for V in "${NAMES[@]}"; do
  R=runs/$V
  echo "== $V"; grep -v -i warp "$OUT/train_$V.log" | tail -16
  cp "$R/history.json" "$OUT/${V}_history.json" 2>/dev/null
  LAST=$(ls "$R/checkpoints" 2>/dev/null | sort -n | tail -1)
  if [ ! -f "$R/summary.json" ] || [ -z "$LAST" ]; then  # killed by TRAIN_T before it stopped itself
    echo "$V: killed before it ended (no summary or no checkpoint): only its history comes back"; continue
  fi
  cp "$R/summary.json" "$OUT/${V}_summary.json"
  (cd runs && tar czf "$FINAL/${V}_policy.tgz" "$V"/config.json "$V"/summary.json "$V"/history.json \
    "$V/checkpoints/$LAST/_CHECKPOINT_METADATA" "$V/checkpoints/$LAST/policy") || true
done
ls -la "$FINAL"; pack
for i in "${!NAMES[@]}"; do
  V=${NAMES[$i]}
  if [ "${EVAL:-0}" = 1 ]; then
    timeout 150 python3 -m piploco.evaluate "runs/$V" --num-envs ${EVAL_ENVS:-1024} --seconds ${EVAL_S:-20} \
      $([ "${SIM2SIM:-1}" = 1 ] && echo --sim2sim --sim2sim-episodes 2) ${EVAL_FLAGS:-} --json "$OUT/eval_${V}_flat.json" 2>&1 | grep -v -i warp | tail -4
    pack
  fi
  if [ "${KINDS[$i]}" = nlm ] && [ "${XC:-1}" = 1 ]; then
    XT=extreme_command; [ "$V" = nlm ] || XT=extreme_command_$V
    timeout 150 python3 experiments/extreme_command.py "runs/$V" --robots ${XC_ROBOTS:-16} --seconds ${XC_S:-10} \
      --out "$OUT" --tag "$XT" 2>&1 | grep -v -i warp | tail -6
    cp "$OUT/$XT.png" "$FINAL/" 2>/dev/null; pack
  fi
done
