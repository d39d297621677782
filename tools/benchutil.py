"""``mgwarp.bench.util`` under its old name, kept only for tools/bench_backbones.py (``import benchutil``), which
moves last: when it imports ``mgwarp.bench.util`` itself, delete this file."""

from mgwarp.bench.util import *  # noqa: F403
