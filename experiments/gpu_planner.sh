#!/usr/bin/env bash
# The planner issue's GPU evidence, in calls that may be cut short (every result is packed as it lands).
# Usage (device machine, the wheels carried in .whl/ and the shared checkpoint in .cache/):
#   bash experiments/gpu_planner.sh shared   # closed loop on the shared 840-iteration checkpoint, while a
#                                            # paper-preset policy trains alongside (TRAIN=0: no training)
#   bash experiments/gpu_planner.sh new      # the same experiments on that newly trained policy
# Experiments (experiments/extreme_command.py): extreme command (2, 2, 0.5) for 10 s, nominal command
# (1, 0, 0) for 10 s, the 0.45 m step-down for 6 s; 16 robots each; planner vs cloned policy vs expert.
# Then planner-only variants (VARIANTS=0 skips them): the model-error gate off (extreme and step-down),
# action prior and roll/pitch bound variants, a fallback margin, the paper's shift warm start.
WHICH=${1:-shared}
TAG=planner_$WHICH; source experiments/gpu_common.sh
SHARED_TGZ=${SHARED_TGZ:-.cache/nlm_paper_840it.tgz}
NEW_TGZ=${NEW_TGZ:-.cache/nlm_new_policy.tgz}
if [ "$WHICH" = shared ]; then
  mkdir -p runs/shared && tar xzf "$SHARED_TGZ" -C runs/shared && RUN=runs/shared/nlm
  if [ "${TRAIN:-1}" = 1 ]; then
    rm -rf runs/nlm_new
    # In the background, packing its policy as soon as it ends (the call may end before the experiments).
    ( XLA_PYTHON_CLIENT_MEM_FRACTION=0.55 timeout ${TRAIN_T:-460} python3 -m piploco.train --preset paper \
        --run-dir runs/nlm_new --time-limit-s ${TRAIN_LIMIT:-330} --checkpoint-every 200 --no-progress \
        --no-tensorboard > "$OUT/train_new.log" 2>&1
      R=runs/nlm_new; LAST=$(ls "$R/checkpoints" | sort -n | tail -1)
      cp "$R/history.json" "$OUT/new_history.json"; cp "$R/summary.json" "$OUT/new_summary.json"
      (cd runs && tar czf "$FINAL/nlm_new_policy.tgz" nlm_new/config.json nlm_new/summary.json nlm_new/history.json \
        "nlm_new/checkpoints/$LAST/_CHECKPOINT_METADATA" "nlm_new/checkpoints/$LAST/policy")
      grep -v -i warp "$OUT/train_new.log" | tail -22 ) &
    TPID=$!
  fi
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.35
else
  [ -d runs/nlm_new/checkpoints ] || { mkdir -p runs && tar xzf "$NEW_TGZ" -C runs; }
  RUN=runs/nlm_new
fi
X="python3 experiments/extreme_command.py $RUN --robots ${ROBOTS:-16} --out $OUT"
run() { echo "== $*"; timeout ${XT:-170} $X "$@" 2>&1 | grep -v -i warp | tail -7; pack; }
run
run --target 1 0 0
run --terrain step_down --target 1 0 0 --seconds 6
if [ "${VARIANTS:-1}" = 1 ]; then
  run --controllers planner --model-error-gate 0 --tag extreme_gate_off
  run --controllers planner --terrain step_down --target 1 0 0 --seconds 6 --model-error-gate 0 --tag step_down_gate_off
  run --controllers planner --action-prior 0.05 --max-roll-pitch 0.2 --tag extreme_prior_0.05_rp_0.2
  run --controllers planner --action-prior 0 --tag extreme_prior_0
  run --controllers planner --action-prior 0.2 --max-roll-pitch 0.2 --tag extreme_prior_0.2_rp_0.2
  run --controllers planner --action-prior 0.2 --tag extreme_prior_0.2
  run --controllers planner --fallback-margin 0.1 --tag extreme_margin_0.1
  run --controllers planner --warm-start shift --tag extreme_shift
fi
[ -n "${TPID:-}" ] && wait "$TPID"
pack
