"""mgwarp benchmarks in one run: ``mgwarp bench`` (:mod:`mgwarp.cli.bench` over :mod:`mgwarp.bench.report`) under the
name BENCHMARKS.md and the lent-GPU scripts use.

    python tools/bench.py --device cuda:0 --json out/bench.json --markdown out/bench.md
    python tools/bench.py --quick --device cpu --only fk,jacobian,ik
"""

from __future__ import annotations

import sys

from mgwarp.cli import main as mgwarp_main


def main(argv: list[str] | None = None) -> int:
    return mgwarp_main(["bench", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
