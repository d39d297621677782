#!/usr/bin/env bash
# One GPU call (after the wheels): planner settings compared at scale. Each variant (VARIANTS, space-separated, each
# TAG or TAG:KEY=VALUE,KEY=VALUE of PlannerConfig fields) runs CONTROLLERS (default dls) on both tasks in WORLDS
# (default 1024) perturbed worlds (q0 + N(0, 0.02 rad), objects N(0, 5 mm) and N(0, 3 deg); world 0 nominal), by
# tools/remote/planner_variants.py. The closed loop is launch-bound on the GPU, so PARALLEL (default 4) processes
# share it, each running every PARALLEL-th variant. CHECKS=1 then runs the CUDA variants of the closed-loop and
# collision tests and tools/bench_control.py (BENCH=0: not the benchmark).
# Usage on the GPU machine:
#   VARIANTS="base rs:round_steer_angle=0.785" WARP_CACHE_PATH=$PWD/runs/cuda_cache bash tools/remote/gpu_planner_sweep.sh
# Writes $OUT/variants.md (the table), $OUT/summaries.tgz (every run's summary JSON and plots) and the logs.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-1024}
PARALLEL=${PARALLEL:-4}
VARIANTS=${VARIANTS:?VARIANTS=\"tag tag:key=value,key=value ...\"}
read -ra controllers <<< "${CONTROLLERS:-dls}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
t0=$SECONDS
read -ra variants <<< "$VARIANTS"
for ((j = 0; j < PARALLEL; j++)); do
  mine=()
  for ((i = j; i < ${#variants[@]}; i += PARALLEL)); do mine+=("${variants[i]}"); done
  ((${#mine[@]})) || continue
  timeout "${LIMIT:-480}" python tools/remote/planner_variants.py --worlds "$WORLDS" --controller "${controllers[@]}" \
    --out "$OUT/runs/p$j" "${mine[@]}" > "$OUT/p$j.log" 2>&1 &
done
wait
echo "[variants] done at $((SECONDS - t0)) s"
{
  head -n 2 "$(ls "$OUT"/runs/p*/variants.md | head -n 1)"
  for f in "$OUT"/runs/p*/variants.md; do tail -n +3 "$f"; done
} > "$OUT/variants.md" 2>/dev/null
cat "$OUT/variants.md"
for f in "$OUT"/p*.log; do grep -q Traceback "$f" && { echo "== $f"; tail -n 8 "$f"; }; done
(cd "$OUT" && tar czf summaries.tgz runs && rm -rf runs)
if [ "${CHECKS:-0}" = 1 ]; then
  timeout "${LIMIT_TESTS:-200}" python -m pytest -q -k cuda tests/test_runner.py tests/test_worlds.py \
    tests/test_collision.py tests/test_control.py tests/test_bench.py -p no:cacheprovider > "$OUT/pytest_cuda.log" 2>&1
  echo "[pytest -k cuda] rc=$? at $((SECONDS - t0)) s: $(tail -n 1 "$OUT/pytest_cuda.log")"
  grep -E "^(FAILED|ERROR)" "$OUT/pytest_cuda.log" | head -20
  [ "${BENCH:-1}" = 1 ] && timeout "${LIMIT_BENCH:-90}" python tools/bench_control.py --device cuda:0 --envs 1 4096 16384 --steps 30 \
    --modes captured --controller dls --kernel-times 3 --json "$OUT/bench_control.json" > "$OUT/bench_control.log" 2>&1
  echo "[bench_control] rc=$? at $((SECONDS - t0)) s"
  grep "^|\|One env" "$OUT/bench_control.log" | head -60
fi
