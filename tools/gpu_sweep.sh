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
# The sweep ends within LIMIT seconds (default 560, under the lent machine's 600 s per command), so the archive
# is always written: a run stops after the last epoch that fits 15 s before the limit (sweep.py --time-limit;
# the timeout at LIMIT itself is for an epoch that outlasts its estimate), and resumes in the next call.
# Across sessions (the machine goes back after a lease, and its checkpoints with it), an unfinished run travels in
# parts of 15 MiB (tools/run_transfer.py):
#   bash tools/gpu_sweep.sh --send STUDY K     # there, the session's last calls, K = 0, 1, ... until "all sent":
#                                              # the newest checkpoint of every unfinished run, batch K in $OUT
#   python tools/run_transfer.py stage FETCHED... --out .gpujob/up   # here: check the parts, group them
#   bash tools/gpu_sweep.sh --receive DIR      # there, next session, one call per group, carrying DIR
# The next sweep call puts the received runs under the sweep folder and resumes them.
# From the environment: DEVICE (default cuda:0), SWEEP_RESULTS (the tracked results, default results/sweep),
# WARP_CACHE_PATH (a carried kernel cache), LIMIT, PARTS_IN (received parts, default /tmp/mgwarp_parts_in),
# PARTS_OUT (packed parts, default /tmp/mgwarp_parts).
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
ROOT=${SWEEP_ROOT:-/tmp/mgwarp_sweep}
PARTS_IN=${PARTS_IN:-/tmp/mgwarp_parts_in}
PARTS_OUT=${PARTS_OUT:-/tmp/mgwarp_parts}
case "${1:-}" in -h | --help | "")
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  [ -n "${1:-}" ]; exit $? ;;
--send)
  STUDY=${2:?usage: bash tools/gpu_sweep.sh --send STUDY [K]}
  [ -d "$ROOT/$STUDY" ] || { echo "gpu_sweep.sh: no $ROOT/$STUDY on this machine" >&2; exit 1; }
  mkdir -p "$OUT"
  python tools/run_transfer.py pack "$ROOT/$STUDY" --out "$PARTS_OUT/$STUDY" &&
    python tools/run_transfer.py batch "$PARTS_OUT/$STUDY" "${3:-0}" --dest "$OUT"
  exit $? ;;
--receive)
  DIR=${2:?usage: bash tools/gpu_sweep.sh --receive DIR}
  [ -d "$DIR" ] || { echo "gpu_sweep.sh: no folder $DIR (carry it)" >&2; exit 1; }
  mkdir -p "$PARTS_IN" && cp -p "$DIR"/* "$PARTS_IN"/ && echo "received $(ls "$DIR" | wc -l) files; $PARTS_IN holds $(ls "$PARTS_IN" | wc -l)"
  exit $? ;;
esac
STUDY=${1:?usage: bash tools/gpu_sweep.sh STUDY [MINUTES] [sweep arguments]}
MINUTES=${2:-7}
shift $(($# < 2 ? $# : 2))
export PYTHONUNBUFFERED=1
source tools/gpu_env.sh
mkdir -p "$OUT" "$ROOT"
TRACKED=${SWEEP_RESULTS:-results/sweep}
[ -d "$TRACKED/$STUDY" ] && cp -rn "$TRACKED/$STUDY" "$ROOT/"
if [ -d "$PARTS_IN" ]; then
  python tools/run_transfer.py unpack "$PARTS_IN" --root "$ROOT" || {
    echo "gpu_sweep.sh: the received parts in $PARTS_IN are not usable (above); receive them again or remove them" >&2
    exit 1
  }
fi
LIMIT=${LIMIT:-560}
timeout "$LIMIT" python tools/sweep.py "$STUDY" --device "${DEVICE:-cuda:0}" --out "$ROOT" --max-minutes "$MINUTES" \
  --time-limit "$(( LIMIT > 40 ? LIMIT - 15 : LIMIT ))" --checkpoint-every 1 --no-progress "$@"
rc=$?
[ -d "$ROOT/$STUDY" ] && tar czf "$OUT/$STUDY.tgz" -C "$ROOT" --exclude=checkpoints --exclude='*.safetensors' \
  --exclude=tb "$STUDY"
exit $rc
