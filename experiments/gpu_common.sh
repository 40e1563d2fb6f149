# Sourced by the experiments/gpu_*.sh scripts on the device machine: install the carried wheels
# (once per machine), set the environment, and pack the stage folder into $OUT/results_$TAG.tgz every
# 15 s and on exit (at most 8 files come back, and a call cut short still returns what it measured).
set -uo pipefail
TAG=${TAG:-run}
python3 -c "import mujoco.mjx, brax" 2>/dev/null || [ -d /tmp/site/mujoco ] || python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1
# One persistent compilation cache for the call's python processes (the same env step and planner
# programs recur across experiments).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
FINAL=${OUT:-/tmp/out}; OUT=/tmp/stage_$TAG; mkdir -p "$OUT" "$FINAL"
pack() { tar czf "$FINAL/results_$TAG.tgz.tmp" -C "$OUT" . && mv "$FINAL/results_$TAG.tgz.tmp" "$FINAL/results_$TAG.tgz"; }
(while sleep 15; do pack; done) & PACKER=$!
trap 'kill $PACKER 2>/dev/null; pack' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
