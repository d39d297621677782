"""``mgwarp bench``: every benchmark area side by side with its baseline, in one report (:mod:`mgwarp.bench.report`;
``python tools/bench.py`` is the same command)."""

from __future__ import annotations

import argparse
from pathlib import Path

SYNOPSIS = ("mgwarp bench [--only fk,ik,...]     every benchmark beside its baseline, with targets (JSON + MD)",)


def cmd_bench(args: argparse.Namespace) -> int:
    """``mgwarp bench``: the exit code is 1 when a section failed (the others still run)."""
    import warp as wp

    from ..bench import util
    from ..bench.report import render_markdown, run_report
    from ..bench.sections import SECTION_ORDER, Context

    wp.config.quiet = not args.verbose
    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    if args.profile:
        wp.config.lineinfo = True
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    if util.is_cuda(device):
        import torch

        if not wp.is_cuda_available() or not torch.cuda.is_available():
            raise ValueError(f"{device} requested but Warp or torch sees no CUDA device")
    names = list(SECTION_ORDER) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in SECTION_ORDER]
    if unknown:
        raise ValueError(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTION_ORDER)}")
    repeats, warmup = (1, 1) if args.profile else (args.repeats, args.warmup)
    if args.profile:
        names = ["fk"]
    ctx = Context(device, args.quick, repeats, warmup, Path(args.profile) if args.profile else None)
    settings = {k: v for k, v in vars(args).items() if k not in ("func", "command")}
    settings |= {"repeats": repeats, "warmup": warmup, "device": device, "sections": names}
    report = run_report(names, ctx, _command_line(args), settings, args.budget, args.json, args.markdown)
    print(render_markdown(report), end="")
    failed = [n for n, rec in report["sections"].items() if rec["status"] == "error"]
    if failed:
        util.log(f"sections with errors: {', '.join(failed)}")
    return 1 if failed else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    import ast
    import importlib.util

    source = Path(importlib.util.find_spec("mgwarp.bench.report").origin).read_text()
    p = subparsers.add_parser(
        "bench",
        help="every benchmark beside its baseline, with the project's targets",
        description=ast.get_docstring(ast.parse(source)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--device", help="Warp/torch device (default: cuda:0 if available, else cpu)")
    p.add_argument("--only", help="comma-separated sections out of fk,libraries,jacobian,ik,data,train,infer,control")
    p.add_argument("--quick", action="store_true", help="small sizes for a CPU smoke run")
    p.add_argument("--repeats", type=int, help="timed repeats for fk, jacobian, ik, train steps, infer")
    p.add_argument("--warmup", type=int, help="warm-up calls for fk and jacobian (default 3)")
    p.add_argument("--budget", type=float, help="skip sections that would start after this many seconds")
    p.add_argument("--profile", metavar="DIR", help="FK kernel under profiler-friendly settings (see above)")
    p.add_argument("--json", metavar="PATH", help="write the full report as JSON")
    p.add_argument("--markdown", metavar="PATH", help="write the Markdown report")
    p.add_argument(
        "--verbose", action="store_true", help="keep Warp's module-load lines (compiled or cached, and how long)"
    )
    p.set_defaults(func=cmd_bench)


def _command_line(args: argparse.Namespace) -> str:
    """The ``mgwarp bench`` command that gives these options (recorded in the report)."""
    parts = ["mgwarp", "bench"]
    for key in ("device", "only", "repeats", "warmup", "budget", "profile", "json", "markdown"):
        if getattr(args, key) is not None:
            parts += [f"--{key}", str(getattr(args, key))]
    return " ".join(parts + [f"--{key}" for key in ("quick", "verbose") if getattr(args, key)])
