"""mgwarp benchmarks in one run: every area side by side with its baseline, ratios, and the project's targets.

Sections (``--only`` picks some, comma-separated, and runs them in the order given; default all, in this order):

  fk        skin-MP FK: Warp skin kernel vs torch gather+matmul vs numpy on the same body transforms; also
            Warp q -> MP (articulated FK + skin FK). Per-call time, MPs/s, speedups, achieved bandwidth (fewest
            bytes the kernel must move / time) beside a measured torch copy of the output size and, on GPUs in
            mgwarp.bench.util.PEAK_BANDWIDTH_TBPS, the datasheet HBM peak.
  libraries q -> MP positions against the libraries users would pick instead, at the fk batch sizes: pytorch-
            kinematics (its batched FK of the URDF's link frames, then the MPs placed in torch; CPU and, on a CUDA
            run, CUDA) and Pinocchio (forwardKinematics + updateFramePlacements per configuration, MPs placed in
            numpy; CPU), each beside Warp q -> MP on the same device, with the largest |MP difference| to Warp.
            Optional libraries (pip install -e ".[bench]"): a missing one gives a "not installed" row.
  jacobian  MP position Jacobians from q: Warp (FK + Jacobian kernels) vs an analytic batched torch chain and
            torch.func.vmap(jacfwd) through the torch FK chain.
  ik        batched DLS IK (mgwarp.ik) vs newton.ik LM on the same targets, starts and iteration budget, and
            warm-started traversal tracking (tools/bench_ik.py).
  data      dataset generation pairs/s, shards written (tools/bench_data.py); on GPU 1.3M pairs.
  train     training samples/s without (resident pre-made batch) and with the Warp batch pipeline
            (DatasetPairs of a generated dataset and OnTheFlyPairs; on CUDA also with the batches made inside
            the step's CUDA graph), and the share of a step spent producing batches (tools/bench_train.py).
  infer     inference latency at batch 64 per scale preset: eager fp32, and on CUDA bf16, CUDA graph, graph+bf16.
  control   closed-loop control step (1 env) and batched-env throughput (tools/bench_control.py).

Correctness comes before timing: fk and jacobian poison their outputs with NaN, require every entry written,
and record the max abs difference of Warp and of each baseline to float64 references computed without Warp;
libraries records each library's max abs difference to Warp's MPs.

Timing (mgwarp.bench.util): warm-up calls, then the median of repeats, spread = (p90 - p10) / median. On CUDA,
device regions are timed with CUDA events (wp.Event / torch.cuda.Event; Warp and torch share torch's stream),
short calls back to back between one event pair; regions mixing host and device work (IK solves host -> host,
dataset generation, batch pipelines) use a synchronised perf_counter. On CPU everything uses perf_counter.

Output: a Markdown report on stdout (and --markdown FILE): one table per section plus a targets table (met /
missed), ready to paste into BENCHMARKS.md; --json FILE holds, per section, the device name, date, git commit,
package versions, the rows, the target checks ({"target", "value", "met", ...}) and any error. Both files are
rewritten after every section, so a run cut short keeps what finished. A failing section is reported with its
error and the others still run. Progress lines go to stderr.

Sizes: the defaults are for one GPU (the whole run takes a few minutes on an H100); --quick makes every section
small enough for a CPU smoke run of a few minutes.

Profiling the FK kernel (CUDA): --profile DIR runs only the fk section at batch 16384 with one warm-up, one
repeat and one call per repeat, compiles Warp kernels with line info, copies the generated FK module (CUDA
source, PTX/cubin) from Warp's kernel cache to DIR/warp_kernels and writes these commands to DIR/PROFILE.md:

  ncu --set full -k regex:eval_skin -c 4 -o DIR/fk python tools/bench.py --device cuda:0 --profile DIR
  nsys profile --trace cuda,nvtx -o DIR/fk python tools/bench.py --device cuda:0 --profile DIR
  ncu --import DIR/fk.ncu-rep --page details     # then read memory throughput, registers, spills

Examples:

  python tools/bench.py --device cuda:0 --json out/bench.json --markdown out/bench.md
  python tools/bench.py --quick --device cpu --only fk,jacobian,ik
  python tools/bench.py --device cuda:0 --only fk --repeats 1
"""

from __future__ import annotations

import time
import traceback

from mgwarp.bench import sections as bench_sections
from mgwarp.bench import util
from mgwarp.bench.sections import Context, Section, SectionSkipped


# driver -------------------------------------------------------------------------------------------------------------
def run_section(section: Section, ctx: Context, meta: dict) -> dict:
    """Run one section; errors are caught and reported. Returns its JSON record."""
    util.log(f"section {section.name}: start")
    t0 = time.perf_counter()
    record = {"name": section.name, "title": section.title, "status": "ok", "meta": meta, "notes": []}
    try:
        record["notes"] = section.run(ctx, section.rows) or []
    except SectionSkipped as exc:
        record["status"], record["notes"] = "skipped", [str(exc)]
    except Exception as exc:  # report and go on with the other sections
        record["status"], record["error"] = "error", f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)
        util.log(f"section {section.name}: FAILED: {record['error']}")
    record["seconds"] = time.perf_counter() - t0
    record["rows"] = section.rows
    try:
        record["markdown"] = section.table(section.rows) if section.rows else ""
    except Exception as exc:
        record["markdown"] = f"(table failed: {type(exc).__name__}: {exc})"
    try:
        record["targets"] = [{"section": section.name, **t} for t in section.targets(ctx, section.rows)]
    except Exception as exc:
        record["targets"] = []
        record["notes"].append(f"target checks failed: {type(exc).__name__}: {exc}")
    if record["status"] != "ok":
        for t in record["targets"]:
            t["note"] = (
                t["note"] + "; " if t["note"] else ""
            ) + f"section {record['status'].replace('error', 'failed')}"
    util.log(f"section {section.name}: {record['status']} in {record['seconds']:.1f} s")
    return record


def _value(t: dict) -> str:
    if t["value"] is None:
        return "—"
    return f"{t['value']:.3g} {t['unit']}".strip()


def render_markdown(report: dict) -> str:
    """The whole report: a header, one table per section, then the targets table."""
    meta = report["meta"]
    v = meta["versions"]
    lines = [
        "# mgwarp benchmarks",
        "",
        f"{meta['device_name']} (`{meta['device']}`), {meta['date']}, commit {meta['git']['label']}; warp {v['warp']}, "
        f"torch {v['torch']}, newton {v['newton']}, Python {v['python']}. Command: `{report['command']}`.",
    ]
    for rec in report["sections"].values():
        lines += ["", f"## {rec['name']}: {rec['title']}", ""]
        if rec["status"] == "error":
            lines += [f"**error** after {rec['seconds']:.1f} s: `{rec['error']}`", ""]
        elif rec["status"] == "skipped":
            lines += [f"*skipped*: {'; '.join(rec['notes'])}", ""]
        if rec.get("markdown"):
            lines += [rec["markdown"], ""]
        if rec["status"] == "ok":
            lines += [n for n in rec["notes"]] + ([""] if rec["notes"] else [])
        lines.append(f"*{rec['seconds']:.1f} s.*")
    lines += ["", "## Targets", ""]
    body = []
    for t in report["targets"]:
        state = "met" if t["met"] else ("**missed**" if t["applicable"] else "n/a")
        body.append([t["section"], t["target"], _value(t), state, t["note"] or ""])
    lines.append(util.markdown_table(["section", "target", "value", "met", "note"], body, ["l", "l", "r", "l", "l"]))
    return "\n".join(lines) + "\n"


def skipped_section(section: Section, ctx: Context, meta: dict, budget: float) -> dict:
    """The JSON record of a section the time budget left no room for (its targets marked as skipped)."""
    targets = [{"section": section.name, **t} for t in section.targets(ctx, [])]
    for t in targets:
        t["note"] = (t["note"] + "; " if t["note"] else "") + "section skipped"
    return {
        "name": section.name,
        "title": section.title,
        "status": "skipped",
        "meta": meta,
        "notes": [f"time budget of {budget:g} s used up"],
        "seconds": 0.0,
        "rows": [],
        "markdown": "",
        "targets": targets,
    }


def run_report(
    names: list[str],
    ctx: Context,
    command: str,
    settings: dict,
    budget: float | None = None,
    json_path: str | None = None,
    markdown_path: str | None = None,
) -> dict:
    """Runs the sections ``names`` in order (a section that would start after ``budget`` seconds is skipped),
    rewriting ``json_path`` and ``markdown_path`` after every section; returns the report (``meta``, ``command``,
    ``args``: ``settings``, ``sections``, ``targets``)."""
    meta = util.metadata(ctx.device)
    util.log(f"{meta['device_name']} ({ctx.device}), commit {meta['git']['label']}, sections {','.join(names)}")
    report = {"meta": meta, "command": command, "args": settings, "sections": {}, "targets": []}
    sections = bench_sections.make_sections()
    t0 = time.perf_counter()
    for name in names:
        if budget is not None and time.perf_counter() - t0 > budget:
            report["sections"][name] = skipped_section(sections[name], ctx, meta, budget)
            util.log(f"section {name}: skipped (time budget)")
        else:
            report["sections"][name] = run_section(sections[name], ctx, meta)
        report["targets"] = [t for rec in report["sections"].values() for t in rec["targets"]]
        if json_path:
            util.write_json(json_path, report)
        if markdown_path:
            util.write_text(markdown_path, render_markdown(report))
    return report
