#!/usr/bin/env bash
# One GPU call (after the wheels are installed): the closed loop of both pushing tasks on the device.
#   1. `mgwarp tasks` with every controller (dls, and learned / hybrid with the shipped model or CHECKPOINT) in
#      WORLDS (default 1024) perturbed worlds (q0 + N(0, 0.02 rad), objects moved by N(0, 5 mm) and turned by
#      N(0, 3 deg); world 0 nominal), every world re-planning from its own poses;
#   2. the same in one nominal world (the one-world loop on the GPU);
#      (BEFORE=1: 1. again with --no-avoidance, the runs from before collision-free pushing)
#   3. the CUDA variants of the closed-loop tests (runner, worlds, collision);
#   4. tools/bench_control.py: one world and many, eager vs captured, dls and learned.
# Usage on the GPU machine: WARP_CACHE_PATH=runs/cuda_cache bash tools/remote/gpu_eval.sh   (results under $OUT)
# A captured run that fails is retried eagerly (--eager), so one call always brings numbers back.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-1024}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
git log --oneline -1 2>/dev/null | cat
t0=$SECONDS
controllers=(dls learned hybrid)
tasks() {  # TAG LIMIT_S ARGS...: one `mgwarp tasks` call (retried eagerly if the captured one fails)
  local tag=$1 limit=$2
  shift 2
  timeout "$limit" python -m mgwarp.cli tasks --device cuda:0 --no-usd --out "$OUT/$tag" "$@" > "$OUT/$tag.log" 2>&1
  local rc=$?
  if [ $rc -ne 0 ] && [ $rc -ne 124 ]; then
    echo "[$tag] rc=$rc; retrying eagerly"
    tail -5 "$OUT/$tag.log"
    timeout "$limit" python -m mgwarp.cli tasks --device cuda:0 --no-usd --eager --out "$OUT/$tag" "$@" \
      > "$OUT/$tag.eager.log" 2>&1
    rc=$?
  fi
  echo "[$tag] rc=$rc at $((SECONDS - t0)) s, modules compiled: $(grep -c '(compiled)' "$OUT/$tag.log")"
  [ -f "$OUT/$tag/summary.md" ] && cat "$OUT/$tag/summary.md"
  rm -f "$OUT/$tag"/*.csv "$OUT/$tag"/plots/*contact_error.png
}
tasks worlds "${LIMIT_WORLDS:-200}" --worlds "$WORLDS" --q0-std 0.02 --xy-std 0.005 --yaw-std-deg 3 \
  --controller "${controllers[@]}" ${CHECKPOINT:+--checkpoint "$CHECKPOINT"}
tasks one "${LIMIT_ONE:-90}" --controller "${controllers[@]}" ${CHECKPOINT:+--checkpoint "$CHECKPOINT"}
if [ -n "${BEFORE:-}" ]; then  # BEFORE=1: the same perturbed worlds without the avoidance (the runs from before)
  tasks worlds_before "${LIMIT_WORLDS:-200}" --worlds "$WORLDS" --q0-std 0.02 --xy-std 0.005 --yaw-std-deg 3 \
    --controller "${controllers[@]}" ${CHECKPOINT:+--checkpoint "$CHECKPOINT"} --no-avoidance
fi
timeout "${LIMIT_TESTS:-150}" python -m pytest -q -k cuda tests/test_runner.py tests/test_worlds.py tests/test_kinematics.py \
  tests/test_collision.py -p no:cacheprovider > "$OUT/pytest_cuda.log" 2>&1
echo "[pytest -k cuda] rc=$? at $((SECONDS - t0)) s: $(tail -n 1 "$OUT/pytest_cuda.log")"
timeout "${LIMIT_BENCH:-100}" python tools/bench_control.py --device cuda:0 --envs 1 1024 4096 --steps 50 \
  --controller dls learned --checkpoint mgwarp/assets/learned_small.safetensors \
  --json "$OUT/bench_control.json" > "$OUT/bench_control.log" 2>&1
echo "[bench_control] rc=$? at $((SECONDS - t0)) s"
grep "^|\|One env" "$OUT/bench_control.log"
