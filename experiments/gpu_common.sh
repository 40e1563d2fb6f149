# Sourced by the experiments/gpu_*.sh scripts on the device machine: install the carried wheels,
# set the environment, and pack $OUT into one archive every 15 s and on exit (at most 8 files come
# back, and a call that runs past its limit still brings back what it had measured).
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true
FINAL=${OUT:-/tmp/out}; OUT=/tmp/stage; mkdir -p "$OUT" "$FINAL"
pack() { tar czf "$FINAL/results.tgz.tmp" -C "$OUT" . && mv "$FINAL/results.tgz.tmp" "$FINAL/results.tgz"; }
(while sleep 15; do pack; done) & PACKER=$!
trap 'kill $PACKER 2>/dev/null; pack' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
