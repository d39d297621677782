#!/usr/bin/env bash
# One GPU call of a model-recommendation study, resumable across calls and sessions.
# Usage (on the GPU machine, from the repository root, after the wheels are installed):
#   bash tools/remote/gpu_sweep.sh STUDY [MINUTES] [more mgwarp sweep arguments]      # STUDY: backbone, scale, fusion
#
# Runs go under $SWEEP_ROOT (default /tmp/mgwarp_sweep), outside the checkout: the lent machine refreshes the
# working tree before each call and drops files git does not ignore, such as a run's result.json. The folder
# starts from the tracked results/sweep/STUDY (finished runs are skipped; files already on the machine are kept),
# the data is generated there by the first call and kept while the machine is, and every epoch is checkpointed,
# so a run cut by the call's limit resumes in the next call. --max-minutes MINUTES (default 7) stops after the
# run in progress. The call ends with $OUT/STUDY.tgz: the study's folder without data, checkpoints, weights or
# TensorBoard logs; on the development machine `tar xzf STUDY.tgz -C results/sweep` and commit.
# The sweep ends within LIMIT seconds (default 560, under the lent machine's 600 s per command), so the archive
# is always written: a run stops after the last epoch that fits 15 s before the limit (mgwarp sweep --time-limit;
# the timeout at LIMIT itself is for an epoch that outlasts its estimate), and resumes in the next call.
# A sweep that outlasts one call (the lent machine ends what a call leaves running, except a new process session):
#   bash tools/remote/gpu_sweep.sh --start STUDY SECONDS [sweep arguments]   # starts it detached, returns at once
#   bash tools/remote/gpu_sweep.sh --wait STUDY [SECONDS]     # follows its log until it ends or SECONDS pass (default
#                                                      # LIMIT - 15), then writes $OUT/STUDY.tgz and STUDY.log;
#                                                      # status 75 while it still runs, else the sweep's status
# The detached sweep trains through the gaps between calls and stops after the last epoch that ends 15 s before
# SECONDS, checkpointed; it runs the code as it was at --start (a copy under $SWEEP_ROOT/.job), and its log has a
# line per epoch of each run.
# Across sessions (the machine goes back after a lease, and its checkpoints with it), an unfinished run travels in
# parts of 15 MiB (tools/remote/run_transfer.py):
#   bash tools/remote/gpu_sweep.sh --send STUDY K     # there, the session's last calls, K = 0, 1, ... until "all sent":
#                                              # the newest checkpoint of every unfinished run, batch K in $OUT
#   python tools/remote/run_transfer.py stage FETCHED... --out .gpujob/up   # here: check the parts, group them
#   bash tools/remote/gpu_sweep.sh --receive DIR      # there, next session, one call per group, carrying DIR
# The next sweep call (or --start) puts the received runs under the sweep folder and resumes them.
# On a machine of several GPUs the sweep trains on all of them (mgwarp sweep --devices all: one worker per GPU, the
# runs shared out by their locks) unless DEVICE names one.
# From the environment: DEVICE (default cuda:0), SWEEP_RESULTS (the tracked results, default results/sweep),
# WARP_CACHE_PATH (a carried kernel cache), LIMIT, PARTS_IN (received parts, default /tmp/mgwarp_parts_in),
# PARTS_OUT (packed parts, default /tmp/mgwarp_parts).
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
ROOT=${SWEEP_ROOT:-/tmp/mgwarp_sweep}
PARTS_IN=${PARTS_IN:-/tmp/mgwarp_parts_in}
PARTS_OUT=${PARTS_OUT:-/tmp/mgwarp_parts}
JOB=$ROOT/.job
LIMIT=${LIMIT:-560}

die() { echo "gpu_sweep.sh: $*" >&2; exit 1; }
if [ -z "${DEVICE:-}" ] && [ "$(nvidia-smi -L 2>/dev/null | grep -c '^GPU')" -gt 1 ]; then
  DEVICE_ARGS=(--devices all)
else
  DEVICE_ARGS=(--device "${DEVICE:-cuda:0}")
fi
# Whether the detached sweep of this machine still runs: its shell writes rc (atomically) once the sweep has
# exited, so every line of the log is written when rc appears; kill -0 covers a shell killed before it could.
running() { [ -f "$JOB/pid" ] && [ ! -f "$JOB/rc" ] && kill -0 "$(cat "$JOB/pid")" 2>/dev/null; }
refuse_if_running() {
  running && die "a detached sweep (pid $(cat "$JOB/pid"), $(cat "$JOB/study")) is running: --wait for it first"
  return 0
}
# The study's folder seeded from the tracked results, and any received runs put in place.
prepare() {
  export PYTHONUNBUFFERED=1
  source tools/remote/gpu_env.sh
  mkdir -p "$OUT" "$ROOT"
  local tracked=${SWEEP_RESULTS:-results/sweep}
  [ -d "$tracked/$STUDY" ] && cp -rn "$tracked/$STUDY" "$ROOT/"
  if [ -d "$PARTS_IN" ]; then
    python tools/remote/run_transfer.py unpack "$PARTS_IN" --root "$ROOT" ||
      die "the received parts in $PARTS_IN are not usable (above); receive them again or remove them"
  fi
  return 0
}
archive() {
  [ -d "$ROOT/$1" ] && tar czf "$OUT/$1.tgz" -C "$ROOT" --exclude=checkpoints --exclude='*.safetensors' \
    --exclude=tb --exclude=.locks "$1"
}

case "${1:-}" in -h | --help | "")
  sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'
  [ -n "${1:-}" ]; exit $? ;;
--send)
  STUDY=${2:?usage: bash tools/remote/gpu_sweep.sh --send STUDY [K]}
  refuse_if_running
  [ -d "$ROOT/$STUDY" ] || die "no $ROOT/$STUDY on this machine"
  mkdir -p "$OUT"
  python tools/remote/run_transfer.py pack "$ROOT/$STUDY" --out "$PARTS_OUT/$STUDY" &&
    python tools/remote/run_transfer.py batch "$PARTS_OUT/$STUDY" "${3:-0}" --dest "$OUT"
  exit $? ;;
--receive)
  DIR=${2:?usage: bash tools/remote/gpu_sweep.sh --receive DIR}
  [ -d "$DIR" ] || die "no folder $DIR (carry it)"
  mkdir -p "$PARTS_IN" && cp -p "$DIR"/* "$PARTS_IN"/ && echo "received $(ls "$DIR" | wc -l) files; $PARTS_IN holds $(ls "$PARTS_IN" | wc -l)"
  exit $? ;;
--start)
  STUDY=${2:?usage: bash tools/remote/gpu_sweep.sh --start STUDY SECONDS [sweep arguments]}
  FOR=${3:?usage: bash tools/remote/gpu_sweep.sh --start STUDY SECONDS [sweep arguments]}
  [[ $FOR =~ ^[0-9]+$ ]] && ((FOR >= 60)) || die "--start $STUDY $FOR: SECONDS must be a whole number >= 60"
  shift 3
  refuse_if_running
  prepare
  rm -rf "$JOB" && mkdir -p "$JOB/src" || die "cannot make $JOB"
  # The code as it is now: the machine refreshes the working tree between calls.
  cp -r mgwarp tools "$JOB/src/" && rm -rf "$JOB/src/mgwarp/kernels" && cp -r kernels "$JOB/src/mgwarp/kernels" ||
    die "cannot copy the code to $JOB/src"
  if [ -n "${WARP_CACHE_PATH:-}" ] && [ -d "$WARP_CACHE_PATH" ]; then
    cp -r "$WARP_CACHE_PATH" "$JOB/warp_cache" && export WARP_CACHE_PATH=$JOB/warp_cache
  fi
  export PYTHONPATH="$JOB/src${PYTHONPATH:+:$PYTHONPATH}"
  echo "$STUDY" > "$JOB/study"
  # `mgwarp sweep` from the copy: a script's own folder, not the working directory, leads sys.path
  printf 'import sys\nfrom mgwarp.cli import main\nsys.exit(main(["sweep", *sys.argv[1:]]))\n' > "$JOB/sweep.py"
  setsid bash -c 'echo $$ > "$0/pid"; timeout "$1" python "$0/sweep.py" "${@:2}"; echo $? > "$0/rc.tmp"; mv "$0/rc.tmp" "$0/rc"' \
    "$JOB" "$FOR" "$STUDY" "${DEVICE_ARGS[@]}" --out "$ROOT" --time-limit "$((FOR - 15))" \
    --checkpoint-every 1 "$@" > "$JOB/log" 2>&1 < /dev/null &
  for _ in $(seq 50); do [ -s "$JOB/pid" ] && break; sleep 0.1; done
  [ -s "$JOB/pid" ] || die "the detached sweep did not start (log: $JOB/log)"
  echo "gpu_sweep.sh: $STUDY sweep started detached (pid $(cat "$JOB/pid")) for at most $FOR s; log $JOB/log"
  exit 0 ;;
--wait)
  STUDY=${2:?usage: bash tools/remote/gpu_sweep.sh --wait STUDY [SECONDS]}
  WAIT=${3:-$((LIMIT - 15))}
  [[ $WAIT =~ ^[0-9]+$ ]] || die "--wait $STUDY $WAIT: SECONDS must be a whole number"
  [ -f "$JOB/study" ] || die "no detached sweep was started on this machine (--start)"
  [ "$(cat "$JOB/study")" = "$STUDY" ] || die "the detached sweep of this machine is of $(cat "$JOB/study"), not $STUDY"
  mkdir -p "$OUT"
  shown=$(cat "$JOB/shown" 2>/dev/null || echo 0)
  follow() {  # the log's lines not yet shown by this or an earlier --wait
    local lines; lines=$(wc -l < "$JOB/log")
    ((lines > shown)) && sed -n "$((shown + 1)),${lines}p" "$JOB/log"
    shown=$lines; echo "$shown" > "$JOB/shown"
  }
  t0=$SECONDS
  while running && ((SECONDS - t0 < WAIT)); do follow; sleep 2; done
  follow
  archive "$STUDY"; cp "$JOB/log" "$OUT/$STUDY.log"
  if running; then
    echo "gpu_sweep.sh: the detached $STUDY sweep still runs (pid $(cat "$JOB/pid")): --wait again"
    exit 75
  fi
  rc=$(cat "$JOB/rc" 2>/dev/null || echo 1)
  echo "gpu_sweep.sh: the detached $STUDY sweep ended with status $rc"
  exit "$rc" ;;
esac
STUDY=${1:?usage: bash tools/remote/gpu_sweep.sh STUDY [MINUTES] [sweep arguments]}
MINUTES=${2:-7}
shift $(($# < 2 ? $# : 2))
refuse_if_running
prepare
timeout "$LIMIT" python -m mgwarp.cli sweep "$STUDY" "${DEVICE_ARGS[@]}" --out "$ROOT" --max-minutes "$MINUTES" \
  --time-limit "$(( LIMIT > 40 ? LIMIT - 15 : LIMIT ))" --checkpoint-every 1 --no-progress "$@"
rc=$?
archive "$STUDY"
exit $rc
