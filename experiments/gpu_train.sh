#!/usr/bin/env bash
# GPU call 2: NLM (H=5) and HIMLoco trained side by side on one GPU for the same iterations and seed,
# then piploco.evaluate (MJX flat + sim2sim), the extreme-command experiment and the planner benchmark.
# Usage: bash experiments/gpu_train.sh ITERATIONS
source experiments/gpu_common.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
IT=${1:-250}
T="python3 -m piploco.train --preset paper --num-iterations $IT --checkpoint-every 0 --log-every 10 --no-progress --no-tensorboard"
$T --model.variant nlm --run-dir runs/nlm > "$OUT/train_nlm.log" 2>&1 &
$T --model.variant himloco --run-dir runs/himloco > "$OUT/train_himloco.log" 2>&1 &
wait
tail -14 "$OUT/train_nlm.log"; tail -12 "$OUT/train_himloco.log"
pack
cp runs/nlm/history.json "$OUT/nlm_history.json"; cp runs/himloco/history.json "$OUT/himloco_history.json"
cp runs/nlm/summary.json "$OUT/nlm_summary.json"; cp runs/himloco/summary.json "$OUT/himloco_summary.json"
pack
unset XLA_PYTHON_CLIENT_MEM_FRACTION
E="python3 -m piploco.evaluate --num-envs 1024 --seconds 20"
$E runs/nlm --sim2sim --sim2sim-episodes 4 --json "$OUT/eval_nlm_flat.json" 2>&1 | grep -v -i warp | tail -3
pack
$E runs/himloco --json "$OUT/eval_himloco_flat.json" 2>&1 | grep -v -i warp | tail -3
pack
timeout 200 python3 experiments/extreme_command.py runs/nlm --out "$OUT" 2>&1 | grep -v -i warp | tail -5
cp "$OUT/extreme_command.png" "$FINAL/"; pack
(cd runs && tar czf "$FINAL/nlm_policy.tgz" nlm/config.json nlm/checkpoints/*/_CHECKPOINT_METADATA nlm/checkpoints/*/policy) || true
timeout 150 python3 experiments/bench_planner.py --repeats 20 --out "$OUT/bench_planner.json" 2>&1 | grep -v -i warp \
  > "$OUT/bench_planner.log"; tail -13 "$OUT/bench_planner.log"
pack
