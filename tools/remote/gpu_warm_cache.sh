#!/usr/bin/env bash
# One GPU call (after the wheels) that compiles, on the GPU machine, every Warp module the closed loop loads there and
# the CPU-side precompile (tools/precompile_cuda.py) missed, and sends those modules back so that the next session
# carries them in runs/cuda_cache. Measured need (2026-12-25, H200): with the precompiled cache, each of the first
# `mgwarp tasks --worlds 1024` processes still compiled for 80-110 s (sequential) and the simultaneous task for more
# than 80 s (it never finished inside a call's limits), so every GPU eval lost minutes.
# Usage on the GPU machine: WARP_CACHE_PATH=$PWD/runs/cuda_cache bash tools/remote/gpu_warm_cache.sh
#   then here:  tar xzf <files_at>/warm_cache.tgz -C runs/cuda_cache   (the parts: cat warm_cache.tgz.* > warm_cache.tgz)
# Writes $OUT/warm_cache.log (the modules compiled, from Warp's verbose load lines) and $OUT/warm_cache.tgz (split
# into 15 MiB parts when larger).
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
source tools/remote/gpu_env.sh
CACHE=${WARP_CACHE_PATH:?set WARP_CACHE_PATH to the carried cache, e.g. \$PWD/runs/cuda_cache}
mkdir -p "$CACHE"
stamp=$(mktemp)
t0=$SECONDS
for worlds in 1024 1; do  # a few captured steps of each task with each controller, as `mgwarp tasks` runs them
  timeout "${LIMIT:-420}" python - "$worlds" "${DEVICE:-cuda:0}" <<'PY' >> "$OUT/warm_cache.log" 2>&1
import sys
import warp as wp
wp.config.verbose = True
from mgwarp import Robot, Skin
from mgwarp.control.runner import ClosedLoop, Perturbation
from mgwarp.control.tasks import make_task
worlds = int(sys.argv[1])
robot = Robot.default()
skin = Skin.sample(robot)
for task in ("sequential", "simultaneous"):
    for name in ("dls", "learned", "hybrid"):
        loop = ClosedLoop(make_task(task, robot), robot, skin, name, worlds, sys.argv[2],
                          perturbation=Perturbation(q0_std=0.02, object_xy_std=0.005, object_yaw_std=0.05),
                          max_steps=5)  # learned, hybrid: the shipped model
        loop.run(progress=False)
        print(f"warmed {task} {name} {worlds} worlds", flush=True)
PY
  echo "[$worlds worlds] rc=$? at $((SECONDS - t0)) s"
done
echo "modules compiled here: $(grep -c '(compiled)' "$OUT/warm_cache.log")"
grep '(compiled)' "$OUT/warm_cache.log" | sed 's/ load on device.*took/:/' | head -40
(cd "$CACHE" && find . -type f -newer "$stamp" -print0 | tar czf "$OUT/warm_cache.tgz" --null -T -)
size=$(stat -c %s "$OUT/warm_cache.tgz")
echo "warm_cache.tgz: $((size / 1024)) KiB of new cache files"
if ((size > 15 * 1024 * 1024)); then
  split -b 15M -d "$OUT/warm_cache.tgz" "$OUT/warm_cache.tgz." && rm "$OUT/warm_cache.tgz"
  ls "$OUT" | grep warm_cache.tgz
fi
