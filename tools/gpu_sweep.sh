#!/usr/bin/env bash
# One GPU call of a model-recommendation study, resumable across calls and sessions.
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/gpu_sweep.sh STUDY [MINUTES] [more tools/sweep.py arguments]      # STUDY: backbone, scale, fusion
#
# Runs go under $SWEEP_ROOT (default /tmp/mgwarp_sweep), outside the checkout: the lent machine refreshes the
# working tree before each call and drops files git does not ignore, such as a run's result.json. The folder
# starts from the tracked results/sweep/STUDY (finished runs are skipped; files already on the machine are kept),
# the data is generated there by the first call and kept while the machine is, and every epoch is checkpointed,
# so a run cut by the call's limit resumes in the next call. --max-minutes MINUTES (default 7) stops after the
# run in progress. The call ends with $OUT/STUDY.tgz: the study's folder without data, checkpoints, weights or
# TensorBoard logs; on the development machine `tar xzf STUDY.tgz -C results/sweep` and commit.
# The sweep is stopped after LIMIT seconds (default 560, under the lent machine's 600 s per command), so the
# archive is always written; a run cut off there resumes from its last epoch in the next call.
# From the environment: DEVICE (default cuda:0), SWEEP_RESULTS (the tracked results, default results/sweep),
# WARP_CACHE_PATH (a carried kernel cache), LIMIT.
set -uo pipefail
case "${1:-}" in -h | --help | "")
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  [ -n "${1:-}" ]; exit $? ;;
esac
STUDY=${1:?usage: bash tools/gpu_sweep.sh STUDY [MINUTES] [sweep arguments]}
MINUTES=${2:-7}
shift $(($# < 2 ? $# : 2))
OUT=${OUT:-/tmp/gpu_out}
ROOT=${SWEEP_ROOT:-/tmp/mgwarp_sweep}
export PYTHONUNBUFFERED=1
source tools/gpu_env.sh
mkdir -p "$OUT" "$ROOT"
TRACKED=${SWEEP_RESULTS:-results/sweep}
[ -d "$TRACKED/$STUDY" ] && cp -rn "$TRACKED/$STUDY" "$ROOT/"
timeout "${LIMIT:-560}" python tools/sweep.py "$STUDY" --device "${DEVICE:-cuda:0}" --out "$ROOT" --max-minutes "$MINUTES" \
  --checkpoint-every 1 --no-progress "$@"
rc=$?
[ -d "$ROOT/$STUDY" ] && tar czf "$OUT/$STUDY.tgz" -C "$ROOT" --exclude=checkpoints --exclude='*.safetensors' \
  --exclude=tb "$STUDY"
exit $rc
