#!/usr/bin/env bash
# Issue #44's IK-with-clearance test on CUDA, and the distribution it asserts (results under $OUT).
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/remote/gpu_ik_clearance.sh
# 1. The CUDA variants of the clearance-IK tests of tests/test_collision.py (ids "test_x[cuda:0]"):
#    test_ik_clearance_ends_a_colliding_solution_clear (64 rows started 1e-5 rad apart, with adaptive damping),
#    test_ik_adaptive_damping_never_takes_a_worse_step, test_ik_adaptive_damping_steps_match_a_numpy_reference and
#    the other test_ik_clearance_* tests (6 CUDA tests).
# 2. tools/ik_clearance_rows.py on cuda:0, 256 rows, the solver before and with adaptive damping, noise 0 (identical
#    rows: CUDA's atomic sums alone), 1e-6, 1e-5 and 1e-4 rad.
# Time: the tests <= 300 s (kernels compile on first use), the rows <= 240 s: under 9.5 min.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
t0=$SECONDS
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
timeout 300 python -m pytest -v --tb=short -p no:cacheprovider tests/test_collision.py \
  -k "cuda and (ik_clearance or adaptive_damping)" > "$OUT/tests_cuda.txt" 2>&1
echo "pytest rc=$? at $((SECONDS - t0)) s" >> "$OUT/gpu.txt"
timeout 240 python tools/ik_clearance_rows.py --device cuda:0 --rows 256 --noise 0 1e-6 1e-5 1e-4 \
  --settings before adaptive_damping --json "$OUT/ik_clearance_rows_cuda.json" > "$OUT/ik_clearance_rows_cuda.md" 2>&1
echo "ik_clearance_rows rc=$? at $((SECONDS - t0)) s" >> "$OUT/gpu.txt"
tail -n 12 "$OUT/tests_cuda.txt" | cut -c1-300
cat "$OUT/ik_clearance_rows_cuda.md" "$OUT/gpu.txt"
