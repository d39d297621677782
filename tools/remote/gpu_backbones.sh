#!/usr/bin/env bash
# One GPU call of at most 8 minutes: the backbone study's four models at full size, each training step timed at
# batch 256 in bf16 with and without CUDA graphs, every older path beside the default (before vs after), the
# FLOP-bound time beside each measured one, and the torch-profiler kernel table of each default's step
# (tools/bench_backbones.py --profile). Meanwhile the sweep's 1.3M pairs are generated on the machine's CPU into
# $SWEEP_ROOT, so that a sweep started by the next call (while the machine is warm) trains at once.
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/remote/gpu_backbones.sh [BUDGET]     # BUDGET: seconds after which no further row starts (default 330)
# Writes $OUT/backbones.md and $OUT/backbones.json; prints the report. DATA=0 skips the data. BACKBONES (default
# all four: "mlp cnn transformer gnn") picks the backbones timed. CHECK=1 first runs, on the GPU, the tests that
# compare each faster path's training step with the old one's (tests/test_backbone_speed.py -k training_step,
# CUDA autocast, cuBLAS/cuDNN) and the compiled step, captured in the CUDA graph, with the eager one
# (tests/test_compile.py): $OUT/equality.txt (pytest's summary), about a minute.
# From the environment as tools/remote/gpu_sweep.sh: DEVICE (default cuda:0), SWEEP_ROOT (default /tmp/mgwarp_sweep).
set -uo pipefail
case "${1:-}" in -h | --help)
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  exit 0 ;;
esac
BUDGET=${1:-330}
[[ $BUDGET =~ ^[0-9]+$ ]] || { echo "gpu_backbones.sh: BUDGET must be a whole number of seconds, got $BUDGET" >&2; exit 1; }
OUT=${OUT:-/tmp/gpu_out}
ROOT=${SWEEP_ROOT:-/tmp/mgwarp_sweep}
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
mkdir -p "$OUT" "$ROOT"
t0=$SECONDS
data=
if [ "${DATA:-1}" != 0 ]; then  # two cores left to the benchmark's host side (the data does not depend on them)
  python -m mgwarp.cli sweep backbone --data-only --out "$ROOT" --data-workers "$(($(nproc) > 3 ? $(nproc) - 2 : 1))" \
    > "$ROOT/data.log" 2>&1 &
  data=$!
fi
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader 2>&1 | head -n 1
if [ "${CHECK:-0}" = 1 ]; then  # the CUDA variants of the paths' equality tests (the CPU runs them everywhere)
  timeout 300 python -m pytest -q -p no:cacheprovider tests/test_backbone_speed.py tests/test_compile.py \
    -k "(training_step and cuda) or (compiled and cuda)" \
    > "$OUT/equality.txt" 2>&1
  echo "equality tests on CUDA: status $? after $((SECONDS - t0)) s: $(tail -n 1 "$OUT/equality.txt")"
fi
read -r -a backbones <<< "${BACKBONES:-mlp cnn transformer gnn}"
# the last row may start at BUDGET; the slowest (the CNN's F.interpolate path, ~130 ms steps) ends within a minute
timeout "$((BUDGET + 90))" python tools/bench_backbones.py --device "${DEVICE:-cuda:0}" --budget "$BUDGET" --profile \
  --backbones "${backbones[@]}" --json "$OUT/backbones.json" --markdown "$OUT/backbones.md" \
  > /dev/null 2> "$ROOT/bench_progress.txt"
rc=$?
echo "bench_backbones.py: status $rc after $((SECONDS - t0)) s"
if [ -s "$OUT/backbones.md" ]; then cat "$OUT/backbones.md"; else tail -n 20 "$ROOT/bench_progress.txt"; fi
((rc == 0)) || tail -n 8 "$ROOT/bench_progress.txt"
if [ -n "$data" ]; then
  wait "$data"
  echo "data: status $? after $((SECONDS - t0)) s"
  tail -n 2 "$ROOT/data.log"
fi
exit "$rc"
