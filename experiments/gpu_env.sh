# Sourced by the experiments/gpu_*.sh scripts on the device machine: install the carried wheels (once
# per machine) and set the environment every python process of the call shares.
python3 -c "import mujoco.mjx, brax" 2>/dev/null || [ -d /tmp/site/mujoco ] || python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:src PYTHONUNBUFFERED=1
# One persistent compilation cache for the call's python processes (the same env step and planner
# programs recur across experiments).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
