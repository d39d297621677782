"""The sections of ``tools/bench.py`` (:mod:`mgwarp.bench.report` runs them): for each benchmark area, what it runs
at which sizes (:data:`SIZES`: on a GPU, and ``--quick`` for a CPU smoke run), its table and its target checks.

A section is a :class:`Section`: ``run(ctx, rows)`` appends its rows as they finish and returns notes, ``table(rows)``
renders them, ``targets(ctx, rows)`` checks the project's targets. It imports its bench module
(``mgwarp.bench.NAME``) only when it runs, so one broken import fails one section. :class:`Context` is what every
section sees: device, sizes, overrides and the shared robot and skin.
"""

from __future__ import annotations

import importlib
import inspect
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mgwarp.bench import util

SECTION_ORDER = ("fk", "libraries", "jacobian", "ik", "data", "train", "infer", "control")

#: Default sizes on a GPU, and with --quick (CPU smoke run).
SIZES = {
    "gpu": {
        "fk": {"batches": [1, 64, 1024, 4096, 16384, 65536], "repeats": 30},
        "libraries": {"repeats": 10, "cpu_max_batch": 4096},  # the fk batches; CPU rows of a CUDA run up to 4096
        "jacobian": {"batches": [64, 1024, 4096], "points": [64, None], "repeats": 20},
        "ik": {
            "batches": [64, 1024],
            "targets": [1, 4, 64],
            "iterations": 30,
            "repeats": 5,
            "traverse_batches": [1024],
            "traverse_targets": [4],
            "traverse_steps": 50,
        },
        "data": {"pairs": 1_300_000, "traversals_per_shard": 4096, "batch_size": 1024, "batches": 50},
        "train": {
            "presets": ["small_5m", "medium_25m"],
            "batch": 256,
            "steps": 10,
            "data_batches": 50,
            "traversals": None,  # OnTheFlyPairs' default, as `mgwarp train --on-the-fly`
            "sources": ["dataset", "onthefly"],  # `mgwarp train --data DIR` and `--on-the-fly`
            "dataset_pairs": 200_000,
        },
        "infer": {"presets": None, "repeats": 50},  # None: every scale preset
        "control": {"envs": [1, 64, 1024], "steps": 200, "warmup": 10},
    },
    "quick": {
        "fk": {"batches": [1, 64, 512], "repeats": 5},
        "libraries": {"repeats": 5, "cpu_max_batch": None},
        "jacobian": {"batches": [4, 32], "points": [16, None], "repeats": 5},
        "ik": {
            "batches": [16],
            "targets": [1, 4],
            "iterations": 10,
            "repeats": 2,
            "traverse_batches": [16],
            "traverse_targets": [4],
            "traverse_steps": 5,
        },
        "data": {"pairs": 20_000, "traversals_per_shard": 64, "batch_size": 256, "batches": 5},
        "train": {
            "presets": ["small_5m"],
            "batch": 8,
            "steps": 3,
            "data_batches": 3,
            "traversals": 1,
            "sources": ["onthefly"],
            "dataset_pairs": 2_000,
        },
        "infer": {"presets": ["small_5m", "medium_25m"], "repeats": 3},
        "control": {"envs": [1, 4], "steps": 5, "warmup": 2},
    },
}
PROFILE_BATCH = 16384


@dataclass
class Context:
    """What every section sees: device, sizes, overrides, and the shared robot and skin (built once)."""

    device: str
    quick: bool
    repeats: int | None = None
    warmup: int | None = None
    profile: Path | None = None
    _robot: object = None
    _skin: object = None

    @property
    def cuda(self) -> bool:
        return util.is_cuda(self.device)

    def sizes(self, section: str) -> dict:
        return dict(SIZES["quick" if self.quick else "gpu"][section])

    def reps(self, default: int) -> int:
        return self.repeats if self.repeats is not None else default

    def warm(self, default: int = 3) -> int:
        return self.warmup if self.warmup is not None else default

    @property
    def robot(self):
        if self._robot is None:
            from mgwarp import Robot

            self._robot = Robot.default()
        return self._robot

    @property
    def skin(self):
        if self._skin is None:
            from mgwarp import Skin

            self._skin = Skin.sample(self.robot)
        return self._skin


@dataclass
class Section:
    name: str
    title: str
    run: Callable[[Context, list], list[str]]  # appends rows as they finish; returns notes
    table: Callable[[list], str]
    targets: Callable[[Context, list], list[dict]]
    rows: list = field(default_factory=list)


def _load(name: str):
    """``mgwarp.bench.NAME``, imported when its section runs."""
    return importlib.import_module(f"mgwarp.bench.{name}")


# fk -----------------------------------------------------------------------------------------------------------------
def run_fk(ctx: Context, rows: list) -> list[str]:
    bench_fk = _load("fk")
    s = ctx.sizes("fk")
    batches, numpy_max, inner = s["batches"], 4096, None
    if ctx.profile is not None:
        batches, numpy_max, inner = [PROFILE_BATCH if ctx.cuda else max(batches)], 0, 1
    bench = bench_fk.FkBench(
        ctx.device,
        ctx.robot,
        ctx.skin,
        repeats=ctx.reps(s["repeats"]),
        warmup=ctx.warm(),
        inner=inner,
        numpy_max_batch=numpy_max,
    )
    for batch in batches:
        rows.append(bench.row(batch))
    notes = [
        "Same body transforms in, MP world positions (batch, N, 3) out; torch gets rotation matrices precomputed. "
        "Warp GB/s counts the fewest bytes the skin kernel must move (positions written, body transforms and MP "
        "data read once); copy GB/s is a torch device copy of the output size (read + write): the achievable "
        "bandwidth. Warp q->MP adds the articulated FK kernel (Kinematics.points). numpy only up to batch 4096."
    ]
    if ctx.cuda and rows and rows[0].get("peak_GBps") is None:
        notes.append(f"{rows[0]['device_name']} is not in the peak-bandwidth table: fraction of peak not reported.")
    if ctx.profile is not None:
        notes.append(_write_profile_notes(ctx))
    return notes


def targets_fk(ctx: Context, rows: list) -> list[dict]:
    rows = [r for r in rows if "torch_over_warp" in r]
    big = max(rows, key=lambda r: r["batch"]) if rows else None
    where = f"batch {big['batch']}" if big else "largest batch"
    speed = big["torch_over_warp"] if big else None
    frac = big.get("warp_frac_of_peak") if big else None
    gpu_note = "" if ctx.cuda else "GPU-only target; not applicable on CPU"
    bw_note = gpu_note
    if big is not None:
        bw_note = (bw_note + "; " if bw_note else "") + f"{100 * big['warp_frac_of_copy']:.0f}% of the measured copy"
        if ctx.cuda and big.get("peak_source"):
            bw_note += f"; peak {big['peak_GBps']:.0f} GB/s, {big['peak_source']}"
    return [
        util.target(f"skin FK >= 10x torch ({where})", speed, 10.0, ">=", "x", ctx.cuda, gpu_note),
        util.target(
            f"skin FK >= 60% of HBM peak bandwidth ({where})",
            None if frac is None else 100.0 * frac,
            60.0,
            ">=",
            "%",
            ctx.cuda,
            bw_note,
        ),
    ]


def _write_profile_notes(ctx: Context) -> str:
    import warp as wp

    out = ctx.profile
    out.mkdir(parents=True, exist_ok=True)
    copied = []
    try:  # the cache folders of the FK module as loaded in this run (source, PTX/cubin, metadata)
        execs = wp.get_module("mgwarp.kernels.fk").execs.values()
        folders = {Path(e.binary_path).parent for e in execs if getattr(e, "binary_path", None)}
    except Exception:
        folders = set()
    for folder in sorted(folders):
        if folder.is_dir():
            shutil.copytree(folder, out / "warp_kernels" / folder.name, dirs_exist_ok=True)
            copied.append(folder.name)
    cmd = f"python tools/bench.py --device {ctx.device}{' --quick' if ctx.quick else ''} --profile {out}"
    batch = PROFILE_BATCH if ctx.cuda else max(ctx.sizes("fk")["batches"])
    text = "\n".join(
        [
            "# Profiling the skin FK kernel",
            "",
            f"Batch {batch}, one warm-up, one repeat of one call per variant; Warp line info on.",
            "",
            f"    ncu --set full -k regex:eval_skin -c 4 -o {out}/fk {cmd}",
            f"    nsys profile --trace cuda,nvtx -o {out}/fk {cmd}",
            f"    ncu --import {out}/fk.ncu-rep --page details",
            "",
            "Generated FK module copied from Warp's kernel cache: " + (", ".join(copied) or "none found"),
            "",
        ]
    )
    util.write_text(out / "PROFILE.md", text)
    return f"Profile mode: commands in {out / 'PROFILE.md'}; Warp FK module sources in {out / 'warp_kernels'}."


# libraries ----------------------------------------------------------------------------------------------------------
#: Agreement asked of q -> MP positions between mgwarp and each library [m].
LIBRARY_AGREEMENT_M = 1e-6


def run_libraries(ctx: Context, rows: list) -> list[str]:
    bench_libraries = _load("libraries")
    s = ctx.sizes("libraries")
    bench = bench_libraries.LibraryBench(
        ctx.device,
        ctx.robot,
        ctx.skin,
        repeats=ctx.reps(s["repeats"]),
        warmup=ctx.warm(2),
        cpu_max_batch=s["cpu_max_batch"],
    )
    rows.extend(bench.missing_rows())
    for batch in ctx.sizes("fk")["batches"]:  # the fk section's batch sizes
        rows.extend(bench.rows(batch))
    notes = [
        "Same q in, MP world positions (batch, N, 3) out, timed per batch beside Warp q->MP (Kinematics.points: "
        "articulated FK + skin FK) on the library's device; library/Warp > 1 means Warp is faster. "
        "pytorch-kinematics: Chain.forward_kinematics_tensor (float32), Pinocchio: forwardKinematics + "
        "updateFramePlacements per configuration (float64); both then place the MPs with one GEMM per link. "
        "max abs diff: the largest |MP position difference| to Warp over the whole batch, checked before timing."
    ]
    if ctx.cuda and s["cpu_max_batch"]:
        notes.append(f"CPU rows of a CUDA run only up to batch {s['cpu_max_batch']}.")
    return notes


def targets_libraries(ctx: Context, rows: list) -> list[dict]:
    """Agreement of q -> MP positions with each library, the largest difference over its rows."""
    out = []
    for library in _load("libraries").LIBRARIES:
        mine = [r for r in rows if r["library"] == library]
        ok = [r["max_abs_diff_m"] for r in mine if r["status"] == "ok"]
        value = max(ok) if ok else None
        note = ", ".join(sorted({r["status"] for r in mine if r["status"] != "ok"}))
        name = f"q -> MP agrees with {library} within {LIBRARY_AGREEMENT_M:g} m"
        out.append(util.target(name, value, LIBRARY_AGREEMENT_M, "<=", "m", bool(ok), note))
    return out


# jacobian -----------------------------------------------------------------------------------------------------------
def run_jacobian(ctx: Context, rows: list) -> list[str]:
    bench_fk = _load("fk")
    s = ctx.sizes("jacobian")
    bench = bench_fk.JacobianBench(ctx.device, ctx.robot, ctx.skin, repeats=ctx.reps(s["repeats"]), warmup=ctx.warm())
    for batch in s["batches"]:
        for k in s["points"]:
            rows.append(bench.row(batch, k))
    return [
        "q in, MP positions (batch, K, 3) and Jacobians (batch, K, 3, dof) out, K MPs spread over the skin. Warp: "
        "articulated FK kernel + point-Jacobian kernel; torch analytic: axis x (p - anchor) on the ancestor "
        "joints, batched; torch.func: vmap(jacfwd) through the torch FK chain. Max errors vs central differences "
        "of the float64 torch chain."
    ]


# ik -----------------------------------------------------------------------------------------------------------------
def run_ik(ctx: Context, rows: list) -> list[str]:
    bench_ik = _load("ik")
    s = ctx.sizes("ik")
    common = {"device": ctx.device, "seed": 0, "robot": ctx.robot, "skin": ctx.skin}
    for k in s["targets"]:
        for batch in s["batches"]:
            solve = bench_ik.run(
                batches=[batch], n_targets=[k], iterations=s["iterations"], repeats=ctx.reps(s["repeats"]), **common
            )
            rows.extend({"table": "solve", **r} for r in solve)
    for k in s["traverse_targets"]:
        traverse = bench_ik.run_traverse(
            batches=s["traverse_batches"], n_targets=[k], steps=s["traverse_steps"], iterations=3, **common
        )
        rows.extend({"table": "traverse", **r} for r in traverse)
    return [
        "Same targets (K MPs at random reachable configurations), same starts (goal + N(0, 0.3 rad)), same "
        "iteration budget; timed from host arrays to host result (synchronised wall clock). newton: "
        + bench_ik.NEWTON_SETTINGS
        + ". Traversal: ours only, targets 2 mm apart, 3 iterations per warm-started step; each iteration "
        "replayed from its captured graph and, for the ratio, launched kernel by kernel."
    ]


def table_ik(rows: list) -> str:
    bench_ik = _load("ik")
    solve = [r for r in rows if r.get("table") == "solve"]
    traverse = [r for r in rows if r.get("table") == "traverse"]
    return bench_ik.format_tables(solve, traverse)


# data ---------------------------------------------------------------------------------------------------------------
def run_data(ctx: Context, rows: list) -> list[str]:
    bench_data = _load("data")
    s = ctx.sizes("data")
    rows.append(
        bench_data.run(
            ctx.device, s["pairs"], s["traversals_per_shard"], s["batch_size"], s["batches"], ctx.robot, ctx.skin
        )
    )
    return [
        "400-step IK traversals written as shards to a temporary folder (q stored, M rebuilt at batch time), one "
        "timed run after a warm-up, synchronised wall clock; on-the-fly: OnTheFlyPairs batches."
    ]


def targets_data(ctx: Context, rows: list) -> list[dict]:
    r = rows[0] if rows else None
    value = r["projected_s_for_1.3M"] if r else None
    note = ""
    if r is not None and r["pairs"] != 1_300_000:
        note = f"projected from {r['pairs']} pairs at {r['pairs_per_s']:.0f} pairs/s"
    return [util.target("1.3M pairs generated in <= 60 s", value, 60.0, "<=", "s", True, note)]


# train / infer ------------------------------------------------------------------------------------------------------
def run_train(ctx: Context, rows: list) -> list[str]:
    bench_train = _load("train")
    s = ctx.sizes("train")
    for source in s["sources"]:
        for preset in s["presets"]:
            rows.extend(
                bench_train.run_train(
                    [preset],
                    ctx.device,
                    source,
                    s["batch"],
                    ctx.reps(s["steps"]),
                    data_batches=s["data_batches"],
                    traversals=s["traversals"],
                    dataset_pairs=s["dataset_pairs"],
                )
            )
    return []


def targets_train(ctx: Context, rows: list) -> list[dict]:
    s = ctx.sizes("train")
    by = {(r["source"], r["preset"]): r for r in rows}
    keys = list(by) or [(source, p) for source in s["sources"] for p in s["presets"]]
    out = []
    for source, p in keys:
        r = by.get((source, p))
        value, note = None, ""
        if r and r.get("in_graph_share") is not None:  # what mgwarp train runs on CUDA: batches inside the graph
            value = 100.0 * r["in_graph_share"]
            note = f"end to end, batches made inside the step's graph: {r['in_graph_samples_per_s']:.0f} samples/s "
            note += f"against {r['resident_samples_per_s']:.0f} on a resident batch; host-made batches: "
            note += f"{100 * r['pipeline_share']:.0f}%"
            if r.get("in_graph_no_prefetch_share") is not None:
                note += f"; rounds made between steps (no prefetch): {100 * r['in_graph_no_prefetch_share']:.1f}%"
        elif r:
            value = 100.0 * r["batch_share"]
            note = f"end to end: {r['pipeline_samples_per_s']:.0f} samples/s with the pipeline, "
            note += f"{r['resident_samples_per_s']:.0f} on a resident batch"
        name = f"Warp batch pipeline <= 10% of a training step ({p}, {source})"
        out.append(util.target(name, value, 10.0, "<=", "%", True, note))
    return out


def run_infer(ctx: Context, rows: list) -> list[str]:
    bench_train = _load("train")
    s = ctx.sizes("infer")
    from mgwarp.model import SCALE_PRESETS

    presets = s["presets"] or list(SCALE_PRESETS)
    for preset in presets:
        rows.extend(bench_train.run_infer([preset], ctx.device, repeats=ctx.reps(s["repeats"])))
    return []


def targets_infer(ctx: Context, rows: list) -> list[dict]:
    r = next((r for r in rows if r["preset"] == "medium_25m"), None)
    value, note = None, "medium_25m not measured"
    if r is not None:
        variant, value = min(r["latency_ms"].items(), key=lambda kv: kv[1])
        note = f"best variant: {variant}"
    return [util.target("25M-preset inference at batch 64 <= 0.5 ms", value, 0.5, "<=", "ms", True, note)]


# control ------------------------------------------------------------------------------------------------------------
def run_control(ctx: Context, rows: list) -> list[str]:
    bench_control = _load("control")
    s = ctx.sizes("control")
    options = {"warmup": s["warmup"]}
    accepted = inspect.signature(bench_control.run).parameters
    options = {k: v for k, v in options.items() if k in accepted}
    util.log(f"control: envs {s['envs']}, {s['steps']} steps")
    rows.extend(bench_control.run(ctx.device, s["envs"], s["steps"], **options))
    util.log(f"control: 1 env, {FAST_SCENE['substeps']} substeps, Newton's collision once per step")
    fast = {"modes": ("captured",) if ctx.cuda else ("eager",), **FAST_SCENE}
    rows.extend(bench_control.run(ctx.device, [1], s["steps"], **options, **fast))
    return ["tools/bench_control.py: " + (bench_control.__doc__ or "").strip().splitlines()[0]]


#: The fast one-env scene setting timed beside the default (5 substeps, collision every substep):
#: ``SceneConfig.fast()`` (2 substeps of 5 ms, Newton's collision once per control step) in
#: bench_control's terms.
FAST_SCENE = {"substeps": 2, "collide": "step"}


def table_control(rows: list) -> str:
    return _load("control").format_table(rows)


def control_rate_hz(rows: list, substeps: int | None = None, collide: str | None = None) -> tuple[float | None, str]:
    """Best control rate [Hz] over the 1-env rows of tools/bench_control.py, and where it came from; ``substeps``
    / ``collide``: only rows of that scene setting (rows without the field count as 5 substeps, "substep").

    Reads ``steps_per_s`` (or a field with "hz" in its name), else 1000 / ``ms_per_step``.
    """
    best, where = None, ""
    for r in rows:
        envs = next((r[k] for k in ("envs", "n_envs", "num_envs") if k in r), None)
        if envs != 1:
            continue
        if substeps is not None and r.get("substeps", 5) != substeps:
            continue
        if collide is not None and r.get("collide", "substep") != collide:
            continue
        hz, key = None, ""
        if isinstance(r.get("steps_per_s"), int | float):
            hz, key = float(r["steps_per_s"]), "steps_per_s"
        else:
            for k, v in r.items():
                if isinstance(v, int | float) and "hz" in k.lower():
                    hz, key = float(v), k
                    break
            else:
                if isinstance(r.get("ms_per_step"), int | float) and r["ms_per_step"] > 0:
                    hz, key = 1000.0 / r["ms_per_step"], "1000 / ms_per_step"
        if hz is not None and (best is None or hz > best):
            label = ", ".join(str(r[k]) for k in ("controller", "mode") if k in r)
            best, where = hz, f"{key}" + (f" ({label})" if label else "")
    return best, where


def targets_control(ctx: Context, rows: list) -> list[dict]:
    """The 1 kHz one-env target, for the default scene and for ``FAST_SCENE``, each from its own rows."""
    out = []
    for label, setting in (
        ("default scene: 5 substeps", {"substeps": 5, "collide": "substep"}),
        (f"{FAST_SCENE['substeps']} substeps, collision once per step", FAST_SCENE),
    ):
        hz, where = control_rate_hz(rows, **setting)
        note = f"best 1-env row: {where}" if where else "no 1-env step rate in the rows"
        if not ctx.cuda:
            note = "GPU-only target; not applicable on CPU; " + note
        name = f"control step (1 env, {label}) >= 1 kHz"
        out.append(util.target(name, hz, 1000.0, ">=", "Hz", ctx.cuda, note))
    return out


class SectionSkipped(Exception):
    """A section that cannot run here (reported as skipped, not as an error)."""


def _no_targets(ctx: Context, rows: list) -> list[dict]:
    return []


def _table(module: str, function: str) -> Callable[[list], str]:
    return lambda rows: getattr(_load(module), function)(rows)


def make_sections() -> dict[str, Section]:
    """The sections; each imports its bench module only when it runs, so one broken import fails one section."""
    return {
        "fk": Section("fk", "Skin-MP forward kinematics", run_fk, _table("fk", "format_table"), targets_fk),
        "libraries": Section(
            "libraries",
            "q -> MP positions vs pytorch-kinematics and Pinocchio",
            run_libraries,
            _table("libraries", "format_table"),
            targets_libraries,
        ),
        "jacobian": Section(
            "jacobian", "MP point Jacobians", run_jacobian, _table("fk", "format_jacobian_table"), _no_targets
        ),
        "ik": Section("ik", "Batched DLS IK vs newton.ik (LM)", run_ik, table_ik, _no_targets),
        "data": Section("data", "Dataset generation", run_data, _table("data", "format_table"), targets_data),
        "train": Section(
            "train",
            "Training with and without the Warp batch pipeline",
            run_train,
            _table("train", "format_train_table"),
            targets_train,
        ),
        "infer": Section(
            "infer",
            "Inference latency at batch 64",
            run_infer,
            _table("train", "format_infer_table"),
            targets_infer,
        ),
        "control": Section("control", "Closed-loop control", run_control, table_control, targets_control),
    }
