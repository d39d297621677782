#!/usr/bin/env bash
# One GPU call (after the wheels are installed): the closed-loop step with the planner's torch ops eager and through
# torch.compile (ClosedLoop(compile_planner=True)), captured in the step's CUDA graph, side by side in one process:
#   1. tools/bench_control.py, sequential task, dls: one world and WORLDS (default 4096), captured, eager vs
#      compiled planner (the rows' build_s is the loop's construction, the compile included);
#   2. tools/count_step_ops.py --compile-planner: torch ops, Warp launches and the kernels the device ran (the
#      captured graph's nodes) of one step, eager and compiled planner;
#   3. the CUDA variants of tests/test_compile_planner.py (the compiled planner in the CUDA graph).
# Usage on the GPU machine: WARP_CACHE_PATH=runs/cuda_cache bash tools/remote/gpu_compile_planner.sh   (under $OUT)
# PARTS (default "bench count tests") picks the parts: each loop compiles its planner (Triton, about a minute on the
# CPU measurement's scale), so when one call's 10 minutes are tight run PARTS=bench, then PARTS="count tests".
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-4096}
PARTS=${PARTS:-bench count tests}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
git log --oneline -1 2>/dev/null | cat
t0=$SECONDS
part() { [[ " $PARTS " == *" $1 "* ]]; }
if part bench; then
  timeout "${LIMIT_BENCH:-420}" python tools/bench_control.py --device cuda:0 --envs 1 "$WORLDS" --steps 200 \
    --modes captured --planner eager compiled --json "$OUT/bench_compile_planner.json" \
    > "$OUT/bench_compile_planner.log" 2>&1
  echo "[bench_control] rc=$? at $((SECONDS - t0)) s"
  cat "$OUT/bench_compile_planner.log"
fi
if part count; then
  timeout "${LIMIT_COUNT:-180}" python tools/count_step_ops.py --device cuda:0 --compile-planner \
    > "$OUT/count_step_ops.log" 2>&1
  echo "[count_step_ops] rc=$? at $((SECONDS - t0)) s"
  grep '^|' "$OUT/count_step_ops.log" || tail -20 "$OUT/count_step_ops.log"
fi
if part tests; then
  timeout "${LIMIT_TESTS:-180}" python -m pytest -q -k cuda tests/test_compile_planner.py -p no:cacheprovider \
    > "$OUT/pytest_compile_planner.log" 2>&1
  echo "[pytest -k cuda] rc=$? at $((SECONDS - t0)) s: $(tail -n 1 "$OUT/pytest_compile_planner.log")"
fi
