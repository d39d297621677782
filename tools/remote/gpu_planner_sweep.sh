#!/usr/bin/env bash
# One GPU call (after the wheels): a planner setting chosen by measurement, then every controller with it.
#   1. dls on both tasks in WORLDS (default 1024) perturbed worlds (q0 + N(0, 0.02 rad), objects N(0, 5 mm) and
#      N(0, 3 deg); world 0 nominal) for each value of PlannerConfig.OPTION in VALUES;
#   2. the value whose worse task has the highest success, with learned and hybrid (the shipped model) in the
#      same worlds, and all three controllers in one nominal world;
#   3. the CUDA variants of the closed-loop and benchmark tests; tools/bench_control.py with a kernel table.
# Usage on the GPU machine: OPTION=rest_weight VALUES="5e-5 5e-4" WARP_CACHE_PATH=runs/cuda_cache \
#   bash tools/remote/gpu_planner_sweep.sh        (summaries and logs under $OUT; per-world CSVs dropped)
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-1024}
OPTION=${OPTION:?OPTION=<PlannerConfig field>}
VALUES=${VALUES:?VALUES=\"v1 v2 ...\"}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
t0=$SECONDS
perturb=(--worlds "$WORLDS" --q0-std 0.02 --xy-std 0.005 --yaw-std-deg 3)
tasks() {  # TAG LIMIT_S ARGS...
  local tag=$1 limit=$2
  shift 2
  timeout "$limit" python -m mgwarp.cli tasks --device cuda:0 --no-usd --out "$OUT/$tag" "$@" > "$OUT/$tag.log" 2>&1
  echo "[$tag] rc=$? at $((SECONDS - t0)) s, modules compiled: $(grep -c '(compiled)' "$OUT/$tag.log")"
  [ -f "$OUT/$tag/summary.md" ] && tail -n +3 "$OUT/$tag/summary.md"
  rm -f "$OUT/$tag"/*.csv "$OUT/$tag"/plots/*contact_error.png
}
for v in $VALUES; do
  tasks "dls_${OPTION}_$v" "${LIMIT_VALUE:-120}" "${perturb[@]}" --controller dls --planner-option "$OPTION=$v"
done
best=$(python - "$OUT" "$OPTION" $VALUES <<'PY'
import json, sys
from pathlib import Path
out, option, values = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
def worst(v):
    rates = [json.loads(f.read_text())["success_rate"] for f in (out / f"dls_{option}_{v}").glob("*_summary.json")]
    return min(rates) if len(rates) == 2 else -1.0
print(max(values, key=worst))
PY
)
echo "best $OPTION: $best"
tasks "worlds_best" "${LIMIT_WORLDS:-200}" "${perturb[@]}" --controller learned hybrid --planner-option "$OPTION=$best"
tasks "one_best" "${LIMIT_ONE:-90}" --controller dls learned hybrid --planner-option "$OPTION=$best"
timeout "${LIMIT_TESTS:-150}" python -m pytest -q -k cuda tests/test_runner.py tests/test_worlds.py tests/test_collision.py \
  tests/test_bench.py -p no:cacheprovider > "$OUT/pytest_cuda.log" 2>&1
echo "[pytest -k cuda] rc=$? at $((SECONDS - t0)) s: $(tail -n 1 "$OUT/pytest_cuda.log")"
timeout "${LIMIT_BENCH:-90}" python tools/bench_control.py --device cuda:0 --envs 1 4096 16384 --steps 30 --modes captured \
  --controller dls --kernel-times 3 --json "$OUT/bench_control.json" > "$OUT/bench_control.log" 2>&1
echo "[bench_control] rc=$? at $((SECONDS - t0)) s"
grep "^|\|One env" "$OUT/bench_control.log" | head -60
