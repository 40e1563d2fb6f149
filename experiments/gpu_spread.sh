#!/usr/bin/env bash
# Issue 11's same-card spreads in one GPU call. For each RUN_TGZ (a packed run directory, e.g.
# .cache/nlm_paper_840it.tgz), each experiment of SPREAD_EXP and each controller (the cloned policy and
# every planner setting of SPREAD_VARIANTS), one experiments/extreme_command.py process runs perturbation
# seeds 0..SEEDS-1 (--perturb 1e-2, 16 robots, spawn seed VSEED) one after another on one compiled
# program; all processes run side by side on the one GPU.
#   SPREAD_EXP: "extreme" (the extreme command (2, 2, 0.5) ramped at 2/s, 10 s; tag spread) and / or
#     "step_down" (the 0.45 m drop 1 m ahead, target (1, 0, 0), 6 s; tag spread_step_down). Default extreme.
#   SPREAD_VARIANTS: "NAME=FLAGS;NAME=FLAGS": the planner settings, as extreme_command.py flags
#     (planner_settings.sh's GTR is setting A of docs/planner.md). Default "planner=$SPREAD_ARGS",
#     SPREAD_ARGS defaulting to setting A. A variant's results are tagged _planner_NAME_ (_planner_ for
#     the name planner), the policy's _policy_.
#   BUDGET_S (420) ends every process; what finished by then is in results_spread.tgz (stage spread/:
#   <name>_<tag>_<controller>_seed<VSEED>_<p>.json, packed as they land), the logs in spread_logs.tgz,
#   and the spread per run, experiment and controller (experiments/noise_floor.py) is printed and
#   written to spread_summary.txt (PTAG=x: results_x.tgz, x_logs.tgz, x_summary.txt, for two runs of
#   the script in one call). ROBOTS (16): robots per run; VSEED (0): the spawn seed.
# Usage (device machine, the wheels carried in .whl/):
#   [SEEDS=4] [BUDGET_S=420] [SPREAD_EXP="step_down extreme"] [SPREAD_VARIANTS="A=...;cw1=..."] \
#     bash experiments/gpu_spread.sh RUN_TGZ [RUN_TGZ ...]
set -uo pipefail
[ $# -ge 1 ] || { echo "usage: bash experiments/gpu_spread.sh RUN_TGZ [RUN_TGZ ...]"; exit 2; }
SEEDS=${SEEDS:-4}; BUDGET=${BUDGET_S:-420}; VSEED=${VSEED:-0}
for v in "$SEEDS" "$BUDGET"; do [[ "$v" =~ ^[1-9][0-9]*$ ]] || { echo "SEEDS and BUDGET_S must be positive integers, got '$v'"; exit 2; }; done
[[ "$VSEED" =~ ^[0-9]+$ ]] || { echo "VSEED must be an integer >= 0, got '$VSEED'"; exit 2; }
for TGZ in "$@"; do [ -f "$TGZ" ] || { echo "no such run archive: $TGZ"; exit 2; }; done
source experiments/planner_settings.sh  # GTR: setting A
EXPS=(${SPREAD_EXP:-extreme})
for e in "${EXPS[@]}"; do [[ "$e" == extreme || "$e" == step_down ]] || { echo "SPREAD_EXP: extreme and / or step_down, got '$e'"; exit 2; }; done
IFS=';' read -ra VARS <<< "${SPREAD_VARIANTS:-planner=${SPREAD_ARGS:-$GTR}}"
NAMES=()
for v in "${VARS[@]}"; do
  n=${v%%=*}
  [[ "$v" == *=* && "$n" =~ ^[A-Za-z0-9.-]+$ ]] || { echo "SPREAD_VARIANTS: NAME=FLAGS entries (NAME of letters, digits, '.', '-'), got '$v'"; exit 2; }
  [[ " ${NAMES[*]} " != *" $n "* ]] || { echo "SPREAD_VARIANTS: the name '$n' twice"; exit 2; }
  NAMES+=("$n")
done
exp_flags() { [ "$1" = extreme ] && echo "--command-ramp 2" || echo "--terrain step_down --target 1 0 0 --seconds 6"; }
exp_tag() { [ "$1" = extreme ] && echo spread || echo spread_step_down; }
ctrl_tag() { case $1 in "") echo policy ;; planner) echo planner ;; *) echo "planner_$1" ;; esac; }  # "": the policy
TAG=${PTAG:-spread}; source experiments/gpu_common.sh  # the wheels; OUT: the stage folder, packed into results_$TAG.tgz
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # many small processes share the GPU
LOGS=/tmp/${TAG}_logs; rm -rf "$OUT/spread" "$LOGS"; mkdir -p "$LOGS" "$OUT/spread"  # this call's results only
SEED_LIST=$(seq -s ' ' 0 $((SEEDS - 1)))
PIDS=(); RUNS=()  # RUNS: "<controller> <tag> <label>" of every process, for the summary
for TGZ in "$@"; do
  NAME=$(basename "$TGZ" .tgz); mkdir -p "runs/$NAME" && tar xzf "$TGZ" -C "runs/$NAME"
  RUN=runs/$NAME/$(tar tzf "$TGZ" | head -1 | cut -d/ -f1)
  for e in "${EXPS[@]}"; do
    X="timeout $BUDGET python3 experiments/extreme_command.py $RUN --robots ${ROBOTS:-16} --out $OUT/spread --seed $VSEED $(exp_flags "$e") --perturb 1e-2 --perturb-seed $SEED_LIST"
    T=${NAME}_$(exp_tag "$e")
    for v in "=" "${VARS[@]}"; do  # the cloned policy (no name, no flags), then each planner setting
      n=${v%%=*}; c=$(ctrl_tag "$n"); ctrl=$([ -z "$n" ] && echo cloned_policy || echo planner)
      ($X --controllers $ctrl ${v#*=} --tag "${T}_${c}_seed$VSEED" > "$LOGS/${T}_$c.log" 2>&1) & PIDS+=($!)
      RUNS+=("$ctrl ${T}_${c}_seed$VSEED $NAME $e $c")
    done
  done
done
echo "${#PIDS[@]} processes, seeds $SEED_LIST each, at most $BUDGET s"
wait "${PIDS[@]}"
SUMMARY=$FINAL/${TAG}_summary.txt; : > "$SUMMARY"
for r in "${RUNS[@]}"; do
  read -r ctrl tag label <<< "$r"
  F=("$OUT"/spread/"${tag}"_[0-9]*.json)
  if [ ! -f "${F[0]}" ]; then echo "== $label: no run finished"
  elif [ ${#F[@]} -lt 2 ]; then echo "== $label: one run finished (${F[0]##*/}), no spread"
  else echo "== $label (${#F[@]} runs)"; python3 experiments/noise_floor.py --controller $ctrl "${F[@]}" 2>&1 | grep -v -i warp
  fi
done 2>&1 | tee -a "$SUMMARY"
tar czf "$FINAL/${TAG}_logs.tgz" -C "$LOGS" .
