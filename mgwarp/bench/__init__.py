"""mgwarp's benchmarks, each area beside its baseline: the library behind ``tools/bench.py`` (every section in one
report) and ``tools/bench_*.py`` (one area each, with more options).

- :mod:`~mgwarp.bench.report`: runs sections in order into one report (JSON + Markdown, targets table);
- :mod:`~mgwarp.bench.sections`: what each section runs, at which sizes, its table and target checks;

- :mod:`~mgwarp.bench.util`: timing (warm-up, median of repeats, CUDA events), device facts, metadata, Markdown;
- :mod:`~mgwarp.bench.fk`: skin-MP FK and MP point Jacobians, Warp vs torch and numpy;
- :mod:`~mgwarp.bench.ik`: batched DLS IK vs ``newton.ik`` (LM), and traversal tracking;
- :mod:`~mgwarp.bench.data`: dataset generation and on-the-fly batches;
- :mod:`~mgwarp.bench.libraries`: q -> MP positions vs pytorch-kinematics and Pinocchio;
- :mod:`~mgwarp.bench.batches`: the training benchmarks' batch producers, and timing a pull of one;
- :mod:`~mgwarp.bench.train`: training throughput and inference latency per preset;
- :mod:`~mgwarp.bench.ddp`: multi-process training throughput;
- :mod:`~mgwarp.bench.control`: the closed-loop control step, one world and many;
- :mod:`~mgwarp.bench.round`: one on-the-fly training round, timed and profiled.
"""
