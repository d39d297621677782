"""mgwarp benchmarks in one run: the command line of :mod:`mgwarp.bench.report` (its docstring lists the sections,
the timing rules and the output)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mgwarp.bench import report as bench_report
from mgwarp.bench.report import SECTION_ORDER, Context, render_markdown, run_report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/bench.py", description=bench_report.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", help="Warp/torch device (default: cuda:0 if available, else cpu)")
    parser.add_argument("--only", help=f"comma-separated sections out of {','.join(SECTION_ORDER)}")
    parser.add_argument("--quick", action="store_true", help="small sizes for a CPU smoke run")
    parser.add_argument("--repeats", type=int, help="timed repeats for fk, jacobian, ik, train steps, infer")
    parser.add_argument("--warmup", type=int, help="warm-up calls for fk and jacobian (default 3)")
    parser.add_argument("--budget", type=float, help="skip sections that would start after this many seconds")
    parser.add_argument("--profile", metavar="DIR", help="FK kernel under profiler-friendly settings (see above)")
    parser.add_argument("--json", metavar="PATH", help="write the full report as JSON")
    parser.add_argument("--markdown", metavar="PATH", help="write the Markdown report")
    parser.add_argument(
        "--verbose", action="store_true", help="keep Warp's module-load lines (compiled or cached, and how long)"
    )
    args = parser.parse_args(argv)

    import warp as wp

    from mgwarp.bench import util

    wp.config.quiet = not args.verbose
    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    if args.profile:
        wp.config.lineinfo = True
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    if util.is_cuda(device):
        import torch

        if not wp.is_cuda_available() or not torch.cuda.is_available():
            parser.error(f"{device} requested but Warp or torch sees no CUDA device")
    names = list(SECTION_ORDER) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in SECTION_ORDER]
    if unknown:
        parser.error(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTION_ORDER)}")
    if args.profile:
        names = ["fk"]
        args.repeats, args.warmup = 1, 1
    ctx = Context(device, args.quick, args.repeats, args.warmup, Path(args.profile) if args.profile else None)
    command = " ".join(["python", "tools/bench.py", *(sys.argv[1:] if argv is None else argv)])
    settings = vars(args) | {"device": device, "sections": names}
    report = run_report(names, ctx, command, settings, args.budget, args.json, args.markdown)
    print(render_markdown(report), end="")
    failed = [n for n, rec in report["sections"].items() if rec["status"] == "error"]
    if failed:
        util.log(f"sections with errors: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
