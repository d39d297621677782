#!/usr/bin/env bash
# One GPU call: train one full-size model of a study, run it in the batched closed loop there, and send it back.
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/remote/gpu_model.sh [STUDY VARIANT SEED [more mgwarp sweep arguments]]
# Default: fusion additive 0, the paper's choice (medium_25m, additive fusion; 1.3M pairs, 20 x 1000 steps).
# The run trains under $MODEL_ROOT (default /tmp/mgwarp_model), not seeded from the tracked results, so it trains
# even where the study has finished; the data is generated there (about 90 s) unless already there. Then
# `mgwarp tasks` runs the learned and hybrid controllers on both pushing tasks in $ENVS perturbed worlds (default
# 1024; every world re-plans from its own object poses).
# The run's best.safetensors comes back in parts of 15 MiB (the lent machine returns files of at most 16 MiB):
# on the development machine, `bash tools/remote/gpu_model.sh --join DIR` checks and joins them into DIR/best.safetensors.
# From the environment: DEVICE (default cuda:0), ENVS, EVAL_LIMIT (default 240 s), WARP_CACHE_PATH.
set -uo pipefail
case "${1:-}" in -h | --help)
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  exit 0 ;;
--join)
  DIR=${2:?usage: bash tools/remote/gpu_model.sh --join DIR}
  cat "$DIR"/best.safetensors.part.* > "$DIR/best.safetensors" && (cd "$DIR" && sha256sum -c best.sha256) || {
    echo "gpu_model.sh: the parts in $DIR do not make the file best.sha256 names" >&2
    exit 1
  }
  exit 0 ;;
esac
STUDY=${1:-fusion}
VARIANT=${2:-additive}
SEED=${3:-0}
shift $(($# < 3 ? $# : 3))
OUT=${OUT:-/tmp/gpu_out}
ROOT=${MODEL_ROOT:-/tmp/mgwarp_model}
DEVICE=${DEVICE:-cuda:0}
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
mkdir -p "$OUT" "$ROOT"
t0=$SECONDS
python -m mgwarp.cli sweep "$STUDY" --device "$DEVICE" --out "$ROOT" --variants "$VARIANT" --only-seeds "$SEED" \
  --no-progress "$@" > "$OUT/train.log" 2>&1
rc=$?
echo "[train] rc=$rc at $((SECONDS - t0)) s"
tail -n 4 "$OUT/train.log"
RUN=$ROOT/$STUDY/$VARIANT/seed$SEED
[ -f "$RUN/best.safetensors" ] || { echo "gpu_model.sh: no $RUN/best.safetensors" >&2; exit 1; }
cp "$RUN/config.json" "$RUN/metrics.csv" "$OUT/" 2>/dev/null
cp "$RUN/result.json" "$OUT/train_result.json" 2>/dev/null
(cd "$RUN" && sha256sum best.safetensors > "$OUT/best.sha256" && split -b 15M -d best.safetensors \
  "$OUT/best.safetensors.part.")
timeout "${EVAL_LIMIT:-240}" python -m mgwarp.cli tasks --device "$DEVICE" --controller learned hybrid \
  --checkpoint "$RUN" --worlds "${ENVS:-1024}" --q0-std 0.02 --xy-std 0.005 --yaw-std-deg 3 --no-usd \
  --out "$OUT/eval_learned" > "$OUT/eval.log" 2>&1
echo "[eval learned] rc=$? at $((SECONDS - t0)) s"
grep -v "^Module \|^   \|^Warp" "$OUT/eval.log" | tail -n 12
