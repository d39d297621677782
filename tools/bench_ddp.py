"""Multi-process training throughput of ``mgwarp train --distributed``.

The command line of :mod:`mgwarp.bench.ddp`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from mgwarp.bench import ddp
from mgwarp.bench.ddp import (
    TINY_MODEL,
    WORLD_SIZES,
    _machine,
    add_efficiency,
    format_table,
    make_dataset_for,
    run_world_size,
    train_split_pairs,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=ddp.__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=ddp.__doc__,
    )
    parser.add_argument("--device", choices=("cuda", "cpu"), help="cuda (one GPU per process, nccl) or cpu (gloo)")
    parser.add_argument(
        "--world-sizes", type=int, nargs="+", metavar="N", help="process counts (default: 1 2 4 8 up to the GPUs)"
    )
    parser.add_argument("--data", metavar="DIR", help="dataset folder (default: generate one in a temporary folder)")
    parser.add_argument("--preset", default="small_5m", help="model preset (default %(default)s)")
    parser.add_argument("--tiny", action="store_true", help=f"tiny model instead of --preset: {TINY_MODEL}")
    parser.add_argument("--batch-per-rank", type=int, default=256, help="samples per process and step (%(default)s)")
    parser.add_argument("--steps", type=int, default=50, help="steps per epoch (default %(default)s)")
    parser.add_argument("--epochs", type=int, default=2, help="timed epochs (default %(default)s)")
    parser.add_argument("--warmup-epochs", type=int, default=1, help="untimed first epochs (default %(default)s)")
    parser.add_argument("--spacing", type=float, help="skin MP spacing [m] of a generated dataset (default skin)")
    parser.add_argument("--threads", type=int, help="OMP_NUM_THREADS per process (default: 1 on cpu, unset on cuda)")
    parser.add_argument("--backend", choices=("nccl", "gloo"), help="override the backend (nccl on cuda, gloo on cpu)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the loss")
    parser.add_argument("--out", metavar="DIR", help="keep the runs (and a generated dataset) here")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args(argv)

    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    gpus = torch.cuda.device_count() if device == "cuda" else 0
    if device == "cuda" and gpus == 0:
        parser.error("--device cuda but no CUDA device is visible")
    limit = gpus if device == "cuda" else min(2, os.cpu_count() or 1)
    sizes = args.world_sizes or [n for n in WORLD_SIZES if n <= limit]
    if device == "cuda" and max(sizes) > gpus:
        parser.error(f"--world-sizes {max(sizes)} needs {max(sizes)} GPUs; {gpus} visible")
    threads = args.threads if args.threads is not None else (1 if device == "cpu" else None)
    model = TINY_MODEL if args.tiny else {"preset": args.preset}

    with tempfile.TemporaryDirectory(prefix="bench_ddp_") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        data = Path(args.data) if args.data else out / "data"
        need = args.steps * args.batch_per_rank * max(sizes)  # every rank's share of --steps global batches
        if not args.data and not (data / "manifest.json").is_file():
            make_dataset_for(data, need, device, args.spacing, threads)
        if (data / "manifest.json").is_file() and (have := train_split_pairs(data)) < need:
            raise SystemExit(
                f"bench_ddp.py: error: the train split of {data} has {have} pairs, --steps {args.steps} x "
                f"--batch-per-rank {args.batch_per_rank} x {max(sizes)} processes need {need}: use fewer steps, "
                "a larger dataset" + ("" if args.data else f", or delete {data} to generate one")
            )
        rows = []
        for n in sizes:
            print(f"{n} process(es) ...", file=sys.stderr)
            run_args = (args.batch_per_rank, args.steps, args.epochs, args.warmup_epochs, threads)
            rows.append(run_world_size(n, data, out, device, model, *run_args, args.backend, args.compile))
    add_efficiency(rows)
    name = "tiny" if args.tiny else args.preset
    print(f"model {name}, {args.batch_per_rank} samples per process and step, {args.steps * args.epochs} timed steps")
    print(f"machine: {_machine(device)}; torch {torch.__version__}\n")
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
