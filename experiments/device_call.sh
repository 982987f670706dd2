#!/usr/bin/env bash
# One device call that advances runs of a study, for the `run` tool of the GPU machine:
#
#   command: TCRL_COMMIT=<HEAD's short hash> BUDGET=520 bash experiments/device_call.sh <study> [<run> ...]
#   carry:   ["experiments/runs/whl_min"]      (the wheels the GPU image lacks; experiments/carry/README.md)
#   timeout_s: BUDGET + 75 or more
#   first:   python experiments/device_trim.py out <the runs it reads>   (64 MiB; `back` after)
#
# Installs the carried wheels, restores the runs from experiments/carry/<run>.tgz (the
# archives of the stages they share first), advances the runs one after another in one
# process for BUDGET seconds (several programs side by side share one GPU's throughput:
# PERFORMANCE.md) and packs each run it touched into $OUT/<run>.tgz. The log goes to
# $OUT/<study>.txt, nvidia-smi's reading once a minute to $OUT/smi.txt.
# Without <run>, every run of the study, in its order.
set -euo pipefail
study=${1:?usage: device_call.sh <study> [<run> ...]}
shift
: "${OUT:?OUT names the folder whose files come back (the device tool sets it)}"
# The device's copy of the tree has no usable .git: provenance.json takes the commit from here.
: "${TCRL_COMMIT:?TCRL_COMMIT names the commit the call runs (git rev-parse --short HEAD)}"
export TCRL_COMMIT XLA_PYTHON_CLIENT_PREALLOCATE=false
# jax's compile cache (tcrl_jax.train's compile_cache) in a git-ignored folder of the tree,
# which the device keeps between the calls of a warm machine: a resume reads its programs
# back instead of compiling them again (a minute or more of every call of 2026-12-24).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/experiments/runs/xla_cache}
# CACHE_KEY_LOG=1: jax logs the parts of each program's cache key, so that two calls' logs
# show why one missed the other's programs (experiments/cache_keys.py A.txt B.txt).
if [[ ${CACHE_KEY_LOG:-} == 1 ]]; then
  export JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler
fi
python=${PYTHON:-python3}
wheels=${WHEELS:-experiments/runs/whl_min}
if compgen -G "$wheels/*.whl" > /dev/null; then
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$wheels"/*.whl
  export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
fi
if command -v nvidia-smi > /dev/null; then
  while sleep 60; do
    nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader
  done >> "$OUT/smi.txt" 2>&1 &
  trap 'kill $! 2> /dev/null || true' EXIT
fi
runs=()
if (($#)); then runs=(--runs "$@"); fi
status=0
"$python" experiments/studies.py run "$study" "${runs[@]}" --unpack-dir experiments/carry \
  --tar-dir "$OUT" --budget-s "${BUDGET:-520}" > "$OUT/$study.txt" 2>&1 || status=$?
# What the tool's output_tail should show: each stage's last progress line and the tables.
grep -E '^\[|^#|^\|' "$OUT/$study.txt" | tail -n 40 || true
exit "$status"
