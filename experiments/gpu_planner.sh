#!/usr/bin/env bash
# The planner issue's GPU evidence, in one call that may be cut short (every result is packed as it lands).
# Usage (device machine, the wheels carried in .whl/):
#   bash experiments/gpu_planner.sh RUN_TGZ [RUN_TGZ ...]
# Each RUN_TGZ is a packed run directory (config, summary, history, the last checkpoint's policy item),
# e.g. .cache/nlm_paper_840it.tgz (the shared one) or gpu_train.sh's nlm_policy.tgz. For each, in order:
# extreme command (2, 2, 0.5) for 10 s, the 0.45 m step-down for 6 s, nominal command (1, 0, 0) for 10 s;
# ROBOTS (16) robots each; planner vs cloned policy vs expert (experiments/extreme_command.py). Outputs
# are named <tgz name>_<experiment>. EVAL=1 first runs piploco.evaluate on flat ground for each.
# Then, on the first run only, variants (VARIANTS=0 skips them): every controller's target ramped from
# rest at 2 per second (--command-ramp 2; planner, cloned policy and expert), then planner-only: the same
# ramp with the tilt guard (--tilt-guard 0), the same with the guard inside the search
# (--guard-samples), the guarded search asking for a dreamed peak 0.005 and 0.01 rad below the policy
# plan's (--tilt-guard -0.005 / -0.01 --guard-samples), offset-free constraints
# off (extreme and step-down), plans applied only when feasible (extreme and step-down), the model-error gate
# off (extreme and step-down), a stronger action prior, a tighter roll/pitch bound, a fallback margin,
# the paper's shift warm start, the ramp with the planner's networks in bfloat16
# (--planner-dtype bfloat16), the same through the fused kernel (--planner-kernel pallas; _resident: its
# resident form at 64 rows a program, the fleet's fastest), the ramp
# with the search varying only the calves, only the rear right calf (the one joint near a limit under
# the policy), or thighs and calves (--searched-joints), or, per call, the
# joints the policy plan's dream brings within 0.1 rad of a limit (--search-near-limit 0.1), and that
# per-call search with the guard inside it (extreme_ramp_2_near_limit_guard; nominal_ and step_down_near_limit_guard
# for the other two experiments; extreme_ramp_2_near_limit_0.05_guard: the same within 0.05 rad), and the
# reference governor, the cloned policy acting under the optimized command (--act policy, GOV; extreme_ramp_2_,
# nominal_ and step_down_governor), and the two together: the governor's command, then the per-call search
# within 0.05 rad around the policy under it (GNL; extreme_ramp_2_, nominal_ and step_down_governed_search;
# extreme_ramp_2_governed_search_cw0.25: the governor's command weight at 0.25; ..._cw0.25_noguard: that
# without the tilt guard; ..._noguard_atr0.5: that with the searched actions within 0.5 of the centre plan;
# nominal_ and step_down_governed_search_cw0.25_noguard_atr0.5: the same on the other two experiments).
# VARIANTS="extreme_ramp_2 ..." runs only the variants named. PTAG names the packed results
# (results_$PTAG.tgz, default planner), for two runs of this script in one call;
# EXPS="extreme nominal" runs only those of the three experiments (EXPS=none: none of them).
# VCTRL="cloned_policy planner" runs the variants for those controllers (default: the planner only).
# VSEED=1 spawns the variants from seed 1 (their names end in _seed1). The noise floor of docs/planner.md
# (perturbed runs side by side) is experiments/gpu_spread.sh's.
TAG=${PTAG:-planner}; source experiments/gpu_common.sh
FIRST=""
for TGZ in "$@"; do
  NAME=$(basename "$TGZ" .tgz); mkdir -p "runs/$NAME" && tar xzf "$TGZ" -C "runs/$NAME"
  RUN=runs/$NAME/$(tar tzf "$TGZ" | head -1 | cut -d/ -f1); [ -z "$FIRST" ] && FIRST=$RUN && N=$NAME
  if [ "${EVAL:-0}" = 1 ]; then  # the policy's own figures first: piploco.evaluate on flat ground
    echo "== $NAME evaluate"; timeout 150 python3 -m piploco.evaluate "$RUN" --num-envs ${EVAL_ENVS:-1024} \
      --seconds ${EVAL_S:-20} --json "$OUT/${NAME}_eval_flat.json" 2>&1 | grep -v -i warp | tail -8; pack
  fi
  X="python3 experiments/extreme_command.py $RUN --robots ${ROBOTS:-16} --out $OUT"
  for exp in "extreme" "step_down --terrain step_down --target 1 0 0 --seconds 6" "nominal --target 1 0 0"; do
    set -- $exp; T=$1; shift
    [[ " ${EXPS:-extreme step_down nominal} " == *" $T "* ]] || continue
    echo "== $NAME $T"; timeout ${XT:-170} $X "$@" --tag "${NAME}_$T" 2>&1 | grep -v -i warp | tail -7; pack
  done
done
VARIANTS=${VARIANTS:-all}; [ "$VARIANTS" = 1 ] && VARIANTS=all
VSEED=${VSEED:-0}
source experiments/planner_settings.sh  # GUARD, NLG, GOV, GNU, GNS, GNL, GTR
if [ "$VARIANTS" != 0 ]; then
  X="python3 experiments/extreme_command.py $FIRST --robots ${ROBOTS:-16} --out $OUT --seed $VSEED --controllers ${VCTRL:-planner}"
  VT=$([ "$VSEED" = 0 ] || echo "_seed$VSEED")
  for v in "extreme_ramp_2 --command-ramp 2 --controllers planner cloned_policy expert" \
           "extreme_ramp_2_tilt_guard --command-ramp 2 --tilt-guard 0" \
           "extreme_ramp_2_guard_samples --command-ramp 2 $GUARD" \
           "extreme_ramp_2_guard_below_0.005 --command-ramp 2 --tilt-guard -0.005 --guard-samples" \
           "extreme_ramp_2_guard_below_0.01 --command-ramp 2 --tilt-guard -0.01 --guard-samples" \
           "extreme_offset_0 --constraint-offset 0" \
           "step_down_offset_0 --terrain step_down --target 1 0 0 --seconds 6 --constraint-offset 0" \
           "extreme_feasible_only --feasible-only" \
           "step_down_feasible_only --terrain step_down --target 1 0 0 --seconds 6 --feasible-only" \
           "extreme_gate_off --model-error-gate 0" \
           "step_down_gate_off --terrain step_down --target 1 0 0 --seconds 6 --model-error-gate 0" \
           "extreme_prior_0.2 --action-prior 0.2" \
           "extreme_rp_0.2 --max-roll-pitch 0.2" \
           "extreme_margin_0.1 --fallback-margin 0.1" \
           "extreme_shift --warm-start shift" \
           "extreme_ramp_2_bf16 --command-ramp 2 --planner-dtype bfloat16" \
           "extreme_ramp_2_bf16_fused --command-ramp 2 --planner-dtype bfloat16 --planner-kernel pallas" \
           "extreme_ramp_2_bf16_resident --command-ramp 2 --planner-dtype bfloat16 --planner-kernel pallas --planner-kernel-form resident --planner-rows 64" \
           "extreme_ramp_2_search_calf --command-ramp 2 --searched-joints calf" \
           "extreme_ramp_2_search_RR_calf --command-ramp 2 --searched-joints RR_calf_joint" \
           "extreme_ramp_2_search_thigh_calf --command-ramp 2 --searched-joints thigh calf" \
           "extreme_ramp_2_search_near_limit_0.1 --command-ramp 2 --search-near-limit 0.1" \
           "extreme_ramp_2_near_limit_guard --command-ramp 2 $NLG" \
           "extreme_ramp_2_near_limit_0.05_guard --command-ramp 2 --search-near-limit 0.05 $GUARD" \
           "nominal_near_limit_guard --target 1 0 0 $NLG" \
           "step_down_near_limit_guard --terrain step_down --target 1 0 0 --seconds 6 $NLG" \
           "extreme_ramp_2_governor --command-ramp 2 $GOV" \
           "nominal_governor --target 1 0 0 $GOV" \
           "step_down_governor --terrain step_down --target 1 0 0 --seconds 6 $GOV" \
           "extreme_ramp_2_governed_search --command-ramp 2 $GNL" \
           "extreme_ramp_2_governed_search_cw0.25 --command-ramp 2 $GNS --command-weight 0.25" \
           "extreme_ramp_2_governed_search_cw0.25_noguard --command-ramp 2 $GNU --command-weight 0.25" \
           "extreme_ramp_2_governed_search_cw0.25_noguard_atr0.5 --command-ramp 2 $GTR" \
           "nominal_governed_search --target 1 0 0 $GNL" \
           "step_down_governed_search --terrain step_down --target 1 0 0 --seconds 6 $GNL" \
           "nominal_governed_search_cw0.25_noguard_atr0.5 --target 1 0 0 $GTR" \
           "step_down_governed_search_cw0.25_noguard_atr0.5 --terrain step_down --target 1 0 0 --seconds 6 $GTR"; do
    set -- $v; T=$1; shift
    [ "$VARIANTS" = all ] || [[ " $VARIANTS " == *" $T "* ]] || continue
    echo "== $N $T$VT"; timeout ${XT:-170} $X "$@" --tag "${N}_$T$VT" 2>&1 | grep -v -i warp | tail -4; pack
  done
fi
pack
