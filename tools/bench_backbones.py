"""Training step time of the backbone study's models at full size, every path old and new, with the FLOP-bound
time beside each (the command line of :mod:`mgwarp.bench.backbones`, which says what is timed).

    python tools/bench_backbones.py [--device cuda:0] [--backbones cnn transformer] [--steps 20]
    python tools/bench_backbones.py --profile --markdown bb.md --json bb.json   # the GPU call: one md, one json
    python tools/bench_backbones.py --quick --device cpu        # a CPU smoke run: batch 4, 256 MPs
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from mgwarp.bench import backbones
from mgwarp.bench import util as benchutil
from mgwarp.bench.backbones import N_DOF, N_POINTS, PRESETS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/bench_backbones.py",
        description=backbones.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu", help="torch device")
    parser.add_argument("--backbones", nargs="+", choices=list(PRESETS), default=list(PRESETS), help="default all")
    parser.add_argument("--batch-size", type=int, help="training batch (default 256, the sweep's; 4 with --quick)")
    parser.add_argument("--points", type=int, help=f"material points N (default {N_POINTS}; 256 with --quick)")
    parser.add_argument("--steps", type=int, help="timed steps per row (default 20; 2 with --quick)")
    parser.add_argument("--quick", action="store_true", help="small settings for a CPU smoke run")
    parser.add_argument("--only-defaults", action="store_true", help="time only each backbone's default path")
    parser.add_argument("--budget", type=float, metavar="S", help="skip the rows that would start after S seconds")
    parser.add_argument(
        "--rounds", type=int, default=1, metavar="R", help="time every row R times, the rows taking turns (median)"
    )
    parser.add_argument("--json", metavar="FILE", help="also write the rows, profiles and metadata as JSON")
    parser.add_argument("--markdown", metavar="FILE", help="also write the report as Markdown")
    parser.add_argument(
        "--profile",
        nargs="?",
        const="",
        metavar="FILE",
        help="also profile each backbone's eager default step: in the report (and the JSON), and in FILE if given",
    )
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    batch = args.batch_size or (4 if args.quick else 256)
    points = args.points or (256 if args.quick else N_POINTS)
    steps = args.steps or (2 if args.quick else 20)
    for name, value in (("--batch-size", batch), ("--points", points), ("--steps", steps), ("--rounds", args.rounds)):
        if value < 1:
            parser.error(f"{name} must be >= 1, got {value}")
    meta = benchutil.metadata(args.device)
    cuda = torch.device(args.device).type == "cuda"
    peak = backbones.peak_bf16_flops(meta["device_name"]) if cuda else None
    meta["peak_bf16_tflops"] = None if peak is None else peak / 1e12
    state: dict = {"rows": [], "profiles": {}}

    def report(rows: list[dict] | None = None) -> str:  # rewritten after every row: a timeout keeps what finished
        if rows is not None:
            state["rows"] = rows
        rows = state["rows"]
        peak_text = (
            "none: no bf16 peak known here" if peak is None else f"at the dense bf16 peak, {peak / 1e12:g} TFLOP/s"
        )
        text = (
            f"{meta['device_name']} (`{args.device}`), {meta['date']}, commit {meta['git']['label']}, torch "
            f"{torch.__version__}; batch {batch}, N = {points}, median of {steps} timed steps per row"
            + (f" (and of {args.rounds} rounds, the rows taking turns)" if args.rounds > 1 else "")
            + "; training steps "
            f"only; FLOP-bound time: the step's FLOPs {peak_text}.\n\n{backbones.format_sizes(rows, peak)}\n\n"
            f"{backbones.format_table(rows)}\n"
        )
        sections = [
            f"### {preset}: failed: {p['error']}\n"
            if "error" in p
            else backbones.format_profile(preset, p, args.device)
            for preset, p in state["profiles"].items()
        ]
        if sections:
            text += "\n## Where each default's eager step spends its time (torch.profiler)\n\n" + "\n".join(sections)
        if args.json:
            benchutil.write_json(args.json, {"meta": meta, "rows": rows, "profiles": state["profiles"]})
        if args.markdown:
            benchutil.write_text(args.markdown, text)
        return text

    wanted = backbones.plan(args.backbones, cuda)
    if args.only_defaults:
        wanted = [r for r in wanted if r["default"] and not r["cudnn_benchmark"] and r["graphed"] == cuda]
    first = [r for r in wanted if r["default"] and not r["cudnn_benchmark"] and r["graphed"] == cuda]
    rest = [r for r in wanted if r not in first]
    common = dict(batch_size=batch, n_points=points, n_dof=N_DOF, steps=steps, on_row=report, t0=t0, rounds=args.rounds)
    rows = backbones.run(args.backbones, args.device, rows=first, budget_s=args.budget, **common)
    if args.profile is not None:
        for backbone in args.backbones:
            if args.budget is not None and time.perf_counter() - t0 > args.budget:
                state["profiles"][PRESETS[backbone]] = {"error": f"skipped: the budget of {args.budget:g} s was spent"}
                continue
            state["profiles"].update(backbones.profile([backbone], args.device, batch, points, N_DOF))
            report()
        if args.profile:
            sections = [
                f"## {preset}: failed: {p['error']}\n"
                if "error" in p
                else backbones.format_profile(preset, p, args.device)
                for preset, p in state["profiles"].items()
            ]
            benchutil.write_text(args.profile, "\n".join(sections))
    rows = backbones.run(args.backbones, args.device, rows=rest, done=rows, budget_s=args.budget, **common)
    print(report(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
