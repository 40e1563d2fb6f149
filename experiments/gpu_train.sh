#!/usr/bin/env bash
# One GPU call: train the paper preset with one internal-model variant; for NLM, then run the
# extreme-command experiment (the planner needs the GPU). The latest policy (params + normalizers,
# config, summary, history) comes back as VARIANT_policy.tgz for `piploco.evaluate` anywhere.
# EVAL=1 also runs piploco.evaluate (flat, MJX + sim2sim) here.
# Usage (device machine): bash experiments/gpu_train.sh VARIANT [piploco.train overrides...]
#   e.g. bash experiments/gpu_train.sh nlm --time-limit-s 360
V=$1; shift
TAG=train_$V; source experiments/gpu_common.sh
R=runs/$V
timeout 540 python3 -m piploco.train --preset paper --model.variant "$V" --run-dir "$R" \
  --checkpoint-every 250 --log-every 10 --no-progress --no-tensorboard "$@" > "$OUT/train_$V.log" 2>&1
grep -v -i warp "$OUT/train_$V.log" | tail -16
cp "$R/history.json" "$OUT/${V}_history.json"; cp "$R/summary.json" "$OUT/${V}_summary.json"
LAST=$(ls "$R/checkpoints" | sort -n | tail -1)
(cd runs && tar czf "$FINAL/${V}_policy.tgz" "$V"/config.json "$V"/summary.json "$V"/history.json \
  "$V/checkpoints/$LAST/_CHECKPOINT_METADATA" "$V/checkpoints/$LAST/policy") || true
ls -la "$FINAL"; pack
if [ "${EVAL:-0}" = 1 ]; then
  timeout 150 python3 -m piploco.evaluate "$R" --num-envs ${EVAL_ENVS:-1024} --seconds ${EVAL_S:-20} --sim2sim \
    --sim2sim-episodes 2 --json "$OUT/eval_${V}_flat.json" 2>&1 | grep -v -i warp | tail -4
  pack
fi
if [ "$V" = nlm ]; then
  timeout 150 python3 experiments/extreme_command.py "$R" --robots ${XC_ROBOTS:-16} --seconds ${XC_S:-10} \
    --out "$OUT" 2>&1 | grep -v -i warp | tail -6
  cp "$OUT/extreme_command.png" "$FINAL/" 2>/dev/null
fi
pack
