#!/usr/bin/env bash
# One GPU lease: the benchmark report (tools/bench.py), then the CUDA test variants, results written under $OUT.
# Usage (on the GPU machine, after the wheels are installed): bash tools/remote/gpu_session.sh
#
# Time: bench.py <= 240 s (sections that would start after 180 s are skipped and reported as such; the report
# files are rewritten after every section, so a timeout keeps what finished), the per-kernel breakdown of a
# one-env control step <= 70 s, the CUDA tests <= 240 s (they took ~180 s on a fresh H100, compiling kernels):
# the script stays under 9.5 min. The sections with
# project targets run first, then IK (no target) and the library baselines (rows "not installed" unless
# tools/remote/bench_libraries.sh installed them).
# pytest -k cuda selects the device-parametrised variants (ids "test_x[cuda:0]", see tests/conftest.py).
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
t0=$SECONDS
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$OUT/gpu.txt" 2>&1
timeout 240 python tools/bench.py --device cuda:0 --only fk,jacobian,data,train,infer,control,ik,libraries --budget 180 \
  --json "$OUT/bench.json" --markdown "$OUT/bench.md" > "$OUT/bench_stdout.md" 2> "$OUT/bench_progress.txt"
echo "bench.py rc=$? at $((SECONDS - t0)) s" >> "$OUT/gpu.txt"
timeout 70 python tools/bench_control.py --device cuda:0 --envs 1 --modes eager captured --steps 20 --kernel-times 20 \
  > "$OUT/control_kernels.md" 2>&1
echo "bench_control --kernel-times rc=$? at $((SECONDS - t0)) s" >> "$OUT/gpu.txt"
timeout 240 python -m pytest -v --tb=short -k cuda -p no:cacheprovider tests/ > "$OUT/tests_cuda.txt" 2>&1
echo "pytest -k cuda rc=$? at $((SECONDS - t0)) s" >> "$OUT/gpu.txt"
tail -n 45 "$OUT/bench.md" | cut -c1-300
tail -n 4 "$OUT/bench_progress.txt"
tail -n 15 "$OUT/tests_cuda.txt" | cut -c1-300
cat "$OUT/gpu.txt"
