#!/usr/bin/env bash
# Issue 13's reduced Table II slice in one GPU call: experiments/reproduce.py, one process per variant
# side by side on the one GPU (their compiles overlap; XLA_PYTHON_CLIENT_MEM_FRACTION 0.9 / variants each),
# all writing cells into runs/reproduce, then one more pass over every variant that reuses the finished
# cells and writes the combined reproduce.json, reproduce.md and fig3.png. Each cell's history and the
# logs are packed as they land (a call cut short still returns the cells that finished).
# Usage (device machine, the wheels carried in .whl/):
#   [VARIANTS="himloco nlm"] [REPRO_T=480] bash experiments/gpu_reproduce.sh [reproduce.py flags...]
#   default flags: --what table2 --horizons 5 --seeds 3 --robots 1024 --iterations 100 --time-limit-s 300
#   (add --resume to a second run on the same warm machine: the time-cut cells in runs/reproduce continue)
TAG=reproduce; source experiments/gpu_common.sh
VARIANTS=${VARIANTS:-himloco nlm}
ARGS=${*:---what table2 --horizons 5 --seeds 3 --robots 1024 --iterations 100 --time-limit-s 300}
N=$(echo $VARIANTS | wc -w)
PIDS=()
for V in $VARIANTS; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $N, 2))") timeout ${REPRO_T:-480} \
    python3 experiments/reproduce.py $ARGS --variants $V --out runs/reproduce > "$OUT/reproduce_$V.log" 2>&1 &
  PIDS+=($!)
done
wait "${PIDS[@]}"  # not a bare wait: the packer runs in the background too
for c in runs/reproduce/cells/*/; do
  [ -f "$c/history.json" ] && cp "$c/history.json" "$OUT/$(basename "$c")_history.json"
done
DONE=""  # the variants whose cells all finished (a killed cell has no summary.json and is left out)
for V in $VARIANTS; do
  S=(runs/reproduce/cells/${V}_h*/summary.json); [ -f "${S[0]}" ] && DONE="$DONE $V"
done
# (without --resume: this pass only reads the cells, it never trains one further)
[ -n "$DONE" ] && timeout 60 python3 experiments/reproduce.py ${ARGS//--resume/} --variants $DONE --out runs/reproduce 2>&1 \
  | grep -v -i warp | tee "$OUT/reproduce.log"
for f in reproduce.json reproduce.md fig3.png; do cp "runs/reproduce/$f" "$OUT/" 2>/dev/null; done
pack
