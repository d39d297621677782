"""mgwarp's benchmarks, each area beside its baseline: the library behind ``tools/bench.py`` (every section in one
report, :mod:`~mgwarp.bench.report`) and ``tools/bench_*.py`` (one area each, with more options).

- :mod:`~mgwarp.bench.util`: timing (warm-up, median of repeats, CUDA events), device facts, metadata, Markdown;
- :mod:`~mgwarp.bench.fk`: skin-MP FK and MP point Jacobians, Warp vs torch and numpy;
- :mod:`~mgwarp.bench.ik`: batched DLS IK vs ``newton.ik`` (LM), and traversal tracking;
- :mod:`~mgwarp.bench.data`: dataset generation and on-the-fly batches;
- :mod:`~mgwarp.bench.train`: training throughput and inference latency per preset;
- :mod:`~mgwarp.bench.ddp`: multi-process training throughput;
- :mod:`~mgwarp.bench.control`: the closed-loop control step, one world and many;
- :mod:`~mgwarp.bench.round`: one on-the-fly training round, timed and profiled.
"""
