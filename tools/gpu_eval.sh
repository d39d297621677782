#!/usr/bin/env bash
# One GPU call (after the wheels are installed): the closed loop of both pushing tasks on the device.
#   1. `mgwarp tasks` with dls in WORLDS (default 1024) perturbed worlds (q0 + N(0, 0.02 rad), objects moved by
#      N(0, 5 mm) and turned by N(0, 3 deg); world 0 nominal), every world re-planning from its own poses;
#   2. the same in one nominal world (the one-world loop on the GPU);
#   3. tools/bench_control.py: one world and many, eager vs captured, and the fast scene for one world.
#   CHECKPOINT=RUN adds the learned and hybrid controllers to 1 and 2.
# Usage on the GPU machine: bash tools/gpu_eval.sh   (results under $OUT, or /tmp/gpu_out)
# A captured run that fails is retried eagerly (--eager), so one call always brings numbers back.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-1024}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
git log --oneline -1 2>/dev/null | cat
t0=$SECONDS
controllers=(dls)
[ -n "${CHECKPOINT:-}" ] && controllers+=(learned hybrid)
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
  echo "[$tag] rc=$rc at $((SECONDS - t0)) s"
  [ -f "$OUT/$tag/summary.md" ] && cat "$OUT/$tag/summary.md"
}
tasks worlds "${LIMIT_WORLDS:-240}" --worlds "$WORLDS" --q0-std 0.02 --xy-std 0.005 --yaw-std-deg 3 \
  --controller "${controllers[@]}" ${CHECKPOINT:+--checkpoint "$CHECKPOINT"}
tasks one "${LIMIT_ONE:-120}" --controller "${controllers[@]}" ${CHECKPOINT:+--checkpoint "$CHECKPOINT"}
timeout "${LIMIT_BENCH:-150}" python tools/bench_control.py --device cuda:0 --envs 1 1024 4096 --steps 100 \
  --json "$OUT/bench_control.json" > "$OUT/bench_control.log" 2>&1
echo "[bench_control] rc=$? at $((SECONDS - t0)) s"
timeout "${LIMIT_FAST:-60}" python tools/bench_control.py --device cuda:0 --envs 1 --steps 200 --modes captured \
  --substeps 2 --collide step --json "$OUT/bench_control_fast.json" >> "$OUT/bench_control.log" 2>&1
echo "[bench_control fast] rc=$? at $((SECONDS - t0)) s"
grep "^|\|One env" "$OUT/bench_control.log"
