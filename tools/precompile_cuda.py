"""Compile mgwarp's CUDA kernels ahead of time, on a machine without a GPU, into a Warp kernel cache.

    python tools/precompile_cuda.py                                   # sm_90 (H100, H200) into runs/cuda_cache
    python tools/precompile_cuda.py --arch 89 90 --cache /tmp/cache --workload scene
    WARP_CACHE_PATH=runs/cuda_cache mgwarp tasks --device cuda:0 --worlds 1024   # on the GPU machine

A fresh GPU machine compiles every Warp module it loads (Newton's Steel solver and collision pipeline, mgwarp's
FK, IK and contact kernels): minutes of NVRTC work before the first step. Warp's wheel carries NVRTC, so the same
compilation runs on a CPU-only machine. This tool runs a small CPU workload that loads the modules a GPU run
loads (``scene``: the batched pushing tasks, Steel and the MP contacts; ``data``: traversal IK and training
batches; ``ik``: ``tools/bench.py``'s IK section, mgwarp's solver and newton.ik's LM), then compiles each
loaded module for the given CUDA architectures (``warp.compile_aot_module``, CUBIN) and the block sizes its
launches use (:data:`LAUNCH_BLOCK_DIMS`) into ``CACHE/<warp version>/``, where Warp looks first when
``WARP_CACHE_PATH=CACHE``.

A module is found there only if its content hash on the GPU equals the one computed here (same Warp, Newton and
mgwarp code, same kernel overloads); anything else is compiled on the GPU as usual. Warp's ``--verbose`` load
lines on the GPU say which: ``(cached)`` or ``(compiled)``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

WORKLOADS = ("scene", "data", "ik")


def run_workload(name: str) -> None:
    """Load, on the CPU, the Warp modules of one kind of GPU run (a few steps of it)."""
    from mgwarp import Robot, Skin

    robot = Robot.default()
    skin = Skin.sample(robot)
    if name == "scene":
        from mgwarp.control.runner import ClosedLoop
        from mgwarp.control.tasks import make_task
        from mgwarp.sim import SceneConfig

        for task in ("sequential", "simultaneous"):
            for config in (SceneConfig(), SceneConfig().fast()):
                loop = ClosedLoop(make_task(task, robot), robot, skin, "dls", 2, "cpu", config, max_steps=2)
                loop.run(progress=False)
        # Newton loads some narrow-phase kernels only once shapes touch: the default scene's first contacts (the
        # simultaneous forearm on box_a after ~200 steps, the hands on their objects) compile them here too
        for task in ("sequential", "simultaneous"):
            loop = ClosedLoop(make_task(task, robot), robot, skin, "dls", 1, "cpu", SceneConfig(), max_steps=350)
            loop.run(progress=False)
    elif name == "ik":  # tools/bench.py's ik section: mgwarp's IK and newton.ik's LM at its target counts
        from mgwarp.bench import ik as bench_ik
        from mgwarp.bench.sections import SIZES

        sizes = SIZES["gpu"]["ik"]
        common = {"device": "cpu", "robot": robot, "skin": skin}
        bench_ik.run(batches=[2], n_targets=sizes["targets"], iterations=1, repeats=1, **common)
        bench_ik.run_traverse(batches=[2], n_targets=sizes["traverse_targets"], steps=2, **common)
    elif name == "data":
        from mgwarp.data.stream import OnTheFlyPairs
        from mgwarp.data.traversal import TraversalConfig

        source = OnTheFlyPairs(robot, skin, 4, device="cpu", traversals=2, traversal=TraversalConfig(steps=20))
        next(iter(source))
    else:
        raise ValueError(f"unknown workload {name!r}; choose from {', '.join(WORKLOADS)}")


def loaded_modules() -> list:
    """The Warp modules loaded so far (on any device; Warp's module registry has no public accessor)."""
    from warp._src import context

    return [m for m in list(context.user_modules.values()) if m.execs]


#: Block sizes that CUDA launches use instead of a module's own ``block_dim``, by module-name prefix. Warp keys a
#: module's CUDA binary by the launch's block size, and a CPU run cannot tell which one a GPU launch will pick:
#: newton.ik's LM solver launches its tiled normal-equation kernel (``_lm_solve_tiled_<dofs>_<residuals>``, one
#: module per problem size) with ``block_dim=32`` (``TILE_THREADS`` in ``newton/_src/sim/ik/ik_lm_optimizer.py``).
#: Its binaries carry the tile Cholesky's linked device code (~12 MB each for sm_90), so only that size is built.
LAUNCH_BLOCK_DIMS = {"_lm_solve_tiled_": (32,)}


def launch_block_dims(module) -> list[int]:
    """The block sizes to compile ``module`` for: those of :data:`LAUNCH_BLOCK_DIMS` where its name matches, else
    its ``block_dim`` option."""
    for prefix, dims in LAUNCH_BLOCK_DIMS.items():
        if module.name.startswith(prefix):
            return list(dims)
    return [int(module.options["block_dim"])]


def compile_modules(
    modules: list,
    archs: list[int],
    cache: Path,
    workers: int,
    progress: Callable[[], None] | None = None,
    block_dims: Callable[[object], list[int]] = launch_block_dims,
) -> list[dict]:
    """CUBINs of ``modules`` for every arch in ``archs`` and every block size of ``block_dims(module)`` under
    ``cache/<warp version>/``; one row per module, in the order they finish (``progress()`` is called after each)."""
    import warp as wp

    root = cache / wp.config.version
    root.mkdir(parents=True, exist_ok=True)
    wp.config.kernel_cache_dir = str(root)

    def one(module) -> dict:
        t0 = time.perf_counter()
        own = module.options["block_dim"]
        paths = []
        try:
            for dim in block_dims(module):  # each module is compiled by one thread: its options are ours here
                module.options["block_dim"] = dim
                paths += wp.compile_aot_module(module, arch=archs, use_ptx=False)
        except Exception as e:  # a module that cannot build for CUDA here is compiled on the GPU as usual
            return {"module": module.name, "seconds": time.perf_counter() - t0, "error": str(e).splitlines()[0]}
        finally:
            module.options["block_dim"] = own
        return {"module": module.name, "seconds": time.perf_counter() - t0, "files": [str(p) for p in paths]}

    rows = []
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for future in as_completed([pool.submit(one, m) for m in modules]):
            rows.append(future.result())
            if progress:
                progress()
    return rows


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Compile mgwarp's CUDA kernels ahead of time (no GPU needed) into a Warp kernel cache.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="On the GPU machine: WARP_CACHE_PATH=CACHE python ... (Warp's load lines say cached or compiled).",
    )
    p.add_argument("--arch", type=int, nargs="+", default=[90], help="CUDA compute capabilities (default: 90)")
    p.add_argument("--cache", default="runs/cuda_cache", help="cache folder for WARP_CACHE_PATH (default %(default)s)")
    p.add_argument(
        "--workload", nargs="+", choices=WORKLOADS, default=list(WORKLOADS), help="what to load (default: all)"
    )
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="compile threads (default: all cores)")
    p.add_argument("--verbose", action="store_true", help="show Warp's start-up and module-load messages")
    return p


def _run(args: argparse.Namespace) -> int:
    if any(a < 50 for a in args.arch):
        raise ValueError(f"--arch takes compute capabilities such as 80, 89 or 90, got {args.arch}")
    t0 = time.perf_counter()
    for name in args.workload:
        print(f"loading the {name} modules on the CPU ...", flush=True)
        run_workload(name)
    modules = loaded_modules()
    print(f"{len(modules)} modules loaded in {time.perf_counter() - t0:.0f} s; compiling for sm_{args.arch} ...")
    from tqdm import tqdm

    with tqdm(total=len(modules), unit="module", file=sys.stderr) as bar:
        rows = compile_modules(modules, args.arch, Path(args.cache), args.workers, bar.update)
    import warp as wp

    lto = Path(args.cache) / wp.config.version / "lto"
    if lto.is_dir():  # tile kernels' link-time inputs: only compiling reads them, loading a CUBIN does not
        freed = sum(f.stat().st_size for f in lto.rglob("*") if f.is_file()) / 2**20
        shutil.rmtree(lto)
        print(f"removed {lto} ({freed:.0f} MiB of link-time inputs that only compiling reads)")
    failed = [r for r in rows if "error" in r]
    for r in failed:
        print(f"  not compiled: {r['module']}: {r['error']}")
    size = sum(f.stat().st_size for f in Path(args.cache).rglob("*") if f.is_file()) / 2**20
    print(
        f"{len(rows) - len(failed)} of {len(rows)} modules compiled in {time.perf_counter() - t0:.0f} s; "
        f"{args.cache}: {size:.1f} MiB. On the GPU machine: WARP_CACHE_PATH={args.cache}"
    )
    return 0 if not failed else 1


def main(argv: list[str] | None = None) -> int:
    from mgwarp.cli.common import run_tool

    return run_tool(build_parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
