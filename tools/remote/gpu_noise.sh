#!/usr/bin/env bash
# One GPU call (after the wheels are installed): the learned controller's observation-noise curve
# (mgwarp study noise-curve: sigma 0, 1, 2, 5, 10 mm; the shipped model, trained with the paper's noise loss, and
# NOISE_OFF, the same recipe without it; 4 and 1 evaluations per step; WORLDS noise draws per point) and the CUDA
# runs of the observation-noise test (eager and captured).
# Usage on the GPU machine: WARP_CACHE_PATH=runs/cuda_cache NOISE_OFF=runs/I_noiseoff_5k/model.safetensors \
#   bash tools/remote/gpu_noise.sh   (results under $OUT)
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
WORLDS=${WORLDS:-256}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
t0=$SECONDS
timeout "${LIMIT_TESTS:-120}" python -m pytest -q -x -k "observation_noise and cuda" tests/test_runner.py \
  -p no:cacheprovider > "$OUT/pytest_noise.log" 2>&1
echo "[pytest noise cuda] rc=$? at $((SECONDS - t0)) s: $(tail -n 1 "$OUT/pytest_noise.log")"
timeout "${LIMIT_CURVE:-420}" python -m mgwarp.cli study noise-curve --device cuda:0 --worlds "$WORLDS" \
  --model on=mgwarp/assets/learned_small.safetensors --model "off=${NOISE_OFF}" --iterations 4 1 \
  --out "$OUT/noise" > "$OUT/noise.log" 2>&1
echo "[noise_curve] rc=$? at $((SECONDS - t0)) s, modules compiled: $(grep -c '(compiled)' "$OUT/noise.log")"
grep "task=" "$OUT/noise.log"
