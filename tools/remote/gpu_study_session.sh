#!/usr/bin/env bash
# The first call of a GPU session for a full study: the data generated on the CPU while the backbones are timed and
# profiled on the GPU (backbone study only), then the sweep started detached for the rest of the session.
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/remote/gpu_study_session.sh STUDY SECONDS [sweep arguments]   # STUDY: backbone, scale, fusion
#
# SECONDS: how long the work of this call and the sweep may take together, from now: the session's device time
# left minus what must come after the sweep (the --send calls of an unfinished run, about a minute each). The
# sweep runs on after this call returns; follow it with `bash tools/remote/gpu_sweep.sh --wait STUDY`, one call after
# another, until it ends (status 0, or 124 if it was cut by SECONDS), then send what is unfinished
# (`bash tools/remote/gpu_sweep.sh --send STUDY K`). BENCH=0 skips the benchmark. Writes under $OUT: data.log, estimate.md
# (what is left of the study and its training time: mgwarp sweep --estimate) and, for the backbone study,
# bench_backbones.{md,json} and profile_backbones.md (tools/bench_backbones.py --profile).
# From the environment as tools/remote/gpu_sweep.sh: DEVICE, SWEEP_ROOT, WARP_CACHE_PATH, ...
set -uo pipefail
case "${1:-}" in -h | --help | "")
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  [ -n "${1:-}" ]; exit $? ;;
esac
STUDY=$1
FOR=${2:?usage: bash tools/remote/gpu_study_session.sh STUDY SECONDS [sweep arguments]}
[[ $FOR =~ ^[0-9]+$ ]] || { echo "gpu_study_session.sh: SECONDS must be a whole number, got $FOR" >&2; exit 1; }
shift 2
OUT=${OUT:-/tmp/gpu_out}
ROOT=${SWEEP_ROOT:-/tmp/mgwarp_sweep}
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
mkdir -p "$OUT" "$ROOT"
t0=$SECONDS
# two cores left to the benchmark's host side (the data does not depend on the number of workers)
python -m mgwarp.cli sweep "$STUDY" --data-only --out "$ROOT" --data-workers "$(($(nproc) > 3 ? $(nproc) - 2 : 1))" "$@" \
  > "$OUT/data.log" 2>&1 &
data=$!
if [ "$STUDY" = backbone ] && [ "${BENCH:-1}" != 0 ]; then
  timeout 240 python tools/bench_backbones.py --device "${DEVICE:-cuda:0}" --budget 180 --json "$OUT/bench_backbones.json" \
    --markdown "$OUT/bench_backbones.md" --profile "$OUT/profile_backbones.md" > "$OUT/bench_stdout.txt" 2>&1
  echo "bench_backbones.py: status $? after $((SECONDS - t0)) s"
fi
wait "$data"
rc=$?
echo "data: status $rc after $((SECONDS - t0)) s"; tail -n 3 "$OUT/data.log"
((rc == 0)) || exit "$rc"
bash tools/remote/gpu_sweep.sh --start "$STUDY" "$((FOR - (SECONDS - t0)))" "$@" || exit
bench=()
[ -s "$OUT/bench_backbones.json" ] && bench=(--bench "$OUT/bench_backbones.json")
python -m mgwarp.cli sweep "$STUDY" --estimate --device "${DEVICE:-cuda:0}" --out "$ROOT" "${bench[@]}" "$@" \
  | tee "$OUT/estimate.md"
