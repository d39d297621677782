#!/usr/bin/env bash
# One GPU call: batched evaluation of both pushing tasks at 4096 envs (dls; default scene, then --fast) and where an
# on-the-fly training round's time goes, from plans and a CUDA kernel cache made on the CPU machine beforehand:
#   python tools/eval_batched.py --record-only --device cpu --task sequential simultaneous --out PREP/plans
#   python tools/eval_batched.py --record-only --device cpu --task sequential simultaneous --fast --out PREP/plans_fast
#   python tools/precompile_cuda.py --cache PREP/cuda_cache
# then, on the GPU machine (PREP carried): bash tools/gpu_eval.sh PREP   (results under $OUT, or /tmp/gpu_out)
# Time: <= 150 + 70 + 90 s (SKIP_FAST=1 leaves out the --fast scene: <= 220 s).
# Warp's module-load lines are counted: "(cached)" came from PREP/cuda_cache.
set -uo pipefail
PREP=${1:?usage: bash tools/gpu_eval.sh PREP}
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/gpu_env.sh
export WARP_CACHE_PATH="$PWD/$PREP/cuda_cache"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
git log --oneline -1 2>/dev/null | cat
echo "carried cache modules: $(ls "$WARP_CACHE_PATH"/*/ 2>/dev/null | wc -l)"
t0=$SECONDS
run_eval() {  # TAG LIMIT_S ARGS...: one eval_batched call, its log under $OUT, a summary here
  local tag=$1 limit=$2
  shift 2
  timeout "$limit" python tools/eval_batched.py --device cuda:0 --task sequential simultaneous --out "$OUT/$tag" \
    --verbose "$@" > "$OUT/$tag.log" 2>&1
  echo "[$tag] rc=$? at $((SECONDS - t0)) s; modules compiled: $(grep -c '(compiled)' "$OUT/$tag.log"), cached:" \
    "$(grep -c '(cached)' "$OUT/$tag.log")"
  grep "(compiled)" "$OUT/$tag.log" | sed 's/^Module /  compiled: /' | head -30
  grep -v "^Module \|^   \|^Warp" "$OUT/$tag.log" | tail -12
}
run_eval eval_default 150 --plan "$PREP/plans/{task}_plan.npz"
timeout 70 python tools/profile_round.py --device cuda:0 > "$OUT/round_profile.txt" 2>&1
echo "[profile_round] rc=$? at $((SECONDS - t0)) s"
head -45 "$OUT/round_profile.txt"
[ "${SKIP_FAST:-0}" = 1 ] || run_eval eval_fast 90 --fast --plan "$PREP/plans_fast/{task}_plan.npz"
tar czf "$OUT/cuda_cache.tgz" -C "$WARP_CACHE_PATH" . && ls -la "$OUT/cuda_cache.tgz"
