#!/usr/bin/env bash
# Issue 11's same-card spread in one GPU call: for each RUN_TGZ (a packed run directory, as for
# gpu_planner.sh), the cloned policy and the planner side by side on the ramped extreme command with
# every action perturbed (--perturb 1e-2), perturbation seeds 0..SEEDS-1, spawn seed VSEED (0).
# STREAMS_PER_RUN (2) gpu_planner.sh streams per run split its seed range; all streams share the one
# GPU (XLA_PYTHON_CLIENT_MEM_FRACTION 0.6 / streams each; the second stream of a run starts 25 s after
# the first, to reuse its compiled programs). BUDGET_S (420) ends every stream; what finished by then
# comes back as results_sN.tgz (stage spread/: <name>_spread_{policy,planner}_seed<V>_<p>.json), the
# logs as spread_logs.tgz, and the spread per run and controller is printed (experiments/noise_floor.py).
# SPREAD_ARGS: the planner's settings (default: setting A of docs/planner.md). SPREAD_EXP=step_down: the
# 0.45 m step-down (6 s, target (1, 0, 0)) instead of the extreme command (stage spread/:
# <name>_spread_step_down_{policy,planner}_seed<V>_<p>.json).
# Usage (device machine, the wheels carried in .whl/):
#   [SEEDS=4] [STREAMS_PER_RUN=2] [BUDGET_S=420] bash experiments/gpu_spread.sh RUN_TGZ [RUN_TGZ ...]
set -uo pipefail
[ $# -ge 1 ] || { echo "usage: bash experiments/gpu_spread.sh RUN_TGZ [RUN_TGZ ...]"; exit 2; }
SEEDS=${SEEDS:-4}; PER=${STREAMS_PER_RUN:-2}; BUDGET=${BUDGET_S:-420}
for v in "$SEEDS" "$PER" "$BUDGET"; do [[ "$v" =~ ^[1-9][0-9]*$ ]] || { echo "SEEDS, STREAMS_PER_RUN and BUDGET_S must be positive integers, got '$v'"; exit 2; }; done
N=$(($# * PER)); [ "$N" -le 7 ] || { echo "$N streams: at most 7 (8 files come back)"; exit 2; }
[ "$PER" -le "$SEEDS" ] || { echo "STREAMS_PER_RUN ($PER) exceeds SEEDS ($SEEDS)"; exit 2; }
for TGZ in "$@"; do [ -f "$TGZ" ] || { echo "no such run archive: $TGZ"; exit 2; }; done
export SPREAD_EXP=${SPREAD_EXP:-extreme}
source experiments/planner_settings.sh  # GTR: setting A; ST: the spread's tag (checks SPREAD_EXP)
source experiments/gpu_env.sh  # the wheels once, before the streams start
export XT=${XT:-300} EXPS=none VARIANTS=0 SPREAD_ARGS="${SPREAD_ARGS:-$GTR}"
FRAC=$(python3 -c "print(round(0.6 / $N, 3))")
FINAL=${OUT:-/tmp/out}; LOGS=/tmp/spread_logs; mkdir -p "$FINAL" "$LOGS"
PIDS=(); TAGS=(); i=0
for TGZ in "$@"; do
  for ((j = 0; j < PER; j++)); do
    TAGS+=("s$i")
    (sleep $((j * 25)); XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC OUT=$FINAL PTAG=s$i SPREAD_FROM=$((j * SEEDS / PER)) \
      SPREAD=$(((j + 1) * SEEDS / PER)) bash experiments/gpu_planner.sh "$TGZ" > "$LOGS/s$i.log" 2>&1) &
    PIDS+=($!); i=$((i + 1))
  done
done
(sleep "$BUDGET"; pkill -f "experiments/gpu_planner.s[h]"; pkill -f "experiments/extreme_command.p[y]") & KILLER=$!
wait "${PIDS[@]}"; kill $KILLER 2>/dev/null; sleep 2
for t in "${TAGS[@]}"; do [ -d "/tmp/stage_$t" ] && tar czf "$FINAL/results_$t.tgz" -C "/tmp/stage_$t" .; done
tar czf "$FINAL/spread_logs.tgz" -C "$LOGS" .
for TGZ in "$@"; do
  NAME=$(basename "$TGZ" .tgz)
  for c in cloned_policy planner; do  # the results are tagged _${ST}_policy_ and _${ST}_planner_
    F=(/tmp/stage_s*/spread/"${NAME}"_${ST}_${c#cloned_}_seed*.json)
    [ -f "${F[0]}" ] || { echo "== $NAME $c: no run finished"; continue; }
    [ ${#F[@]} -ge 2 ] || { echo "== $NAME $c: one run finished (${F[0]##*/}), no spread"; continue; }
    echo "== $NAME $c"
    python3 experiments/noise_floor.py --controller $c "${F[@]}" 2>&1 | grep -v -i warp
  done
done
