"""``ClosedLoop(compile_planner=True)``: the planner's torch ops through ``torch.compile`` plan what the eager planner
plans, step for step, through a task's pushes; after the constructor's warm-up nothing recompiles."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from mgwarp.control.runner import ClosedLoop, Perturbation
from mgwarp.control.tasks import make_task

#: The planner's float64 state (desired contact points, aims, paths) [m]: Inductor fuses and reorders its float64
#: reductions (norms, dot products), which moves a result by an ulp or so (measured on the CPU over 400 steps of
#: the sequential task: at most 2.8e-17 m). 1e-12 m is that with room, and far below anything the plan resolves.
PLAN_TOL = 1e-12
#: What the planner hands on in float32 (q_plan, Mg) and what the scene makes of it (object poses): the float64
#: differences above are below float32's resolution, so these were bit-equal in the measurement; 1e-6 (the
#: one-world-vs-batch tolerance of test_runner on the CPU) allows a rare different float32 rounding.
WORLD_TOL = 1e-6


@pytest.mark.slow
def test_compiled_planner_plans_what_the_eager_planner_plans(robot, skin):
    """Two worlds (world 1 perturbed) of the sequential task for 400 steps, eager and compiled side by side: box_a's
    push (approach, push, retreat) and the start of cylinder_b's. Every step the same phases, stages and scored MPs
    and the same planned configuration, Mg and desired points; the same object poses and final object errors; the
    compiled step issues a fraction of the eager step's torch ops (the fused kernels are not aten ops)."""
    torch._dynamo.reset()
    spec = make_task("sequential", robot)
    perturbation = Perturbation(q0_std=0.01, object_xy_std=0.005, object_yaw_std=float(np.radians(3)), seed=1)
    loops = [
        ClosedLoop(spec, robot, skin, "dls", 2, "cpu", perturbation=perturbation, max_steps=400, compile_planner=c)
        for c in (False, True)
    ]
    eager, compiled = loops
    assert compiled._plan is not compiled.planner.plan and eager._plan == eager.planner.plan
    phases = set()
    for k in range(400):
        for loop in loops:
            loop.step()
        a, b = eager.planner, compiled.planner
        for name in ("phase", "stage", "scored", "started", "failed"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=0, atol=0, msg=f"step {k}: {name}")
        for name in ("desired", "aim", "path"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=0, atol=PLAN_TOL, msg=f"{k}: {name}")
        for name in ("q_plan", "mg"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=0, atol=WORLD_TOL, msg=f"{k}: {name}")
        torch.testing.assert_close(compiled._poses, eager._poses, rtol=0, atol=WORLD_TOL, msg=f"step {k}: poses")
        phases.update(a.phase[:, 0].tolist())
    assert phases == {0, 1, 2, 3}, "box_a's push ran through approach, push, retreat and done"
    assert (eager.planner.phase[:, 1] == 0).all() and eager.planner.started[:, 1].all(), "cylinder_b's push began"
    ra, rb = (loop._result(1.0, np.zeros(0)) for loop in loops)
    for wa, wb in zip(ra.worlds, rb.worlds, strict=True):
        for name, value in wa["object_final_error_mm"].items():
            assert wb["object_final_error_mm"][name] == pytest.approx(value, abs=1e3 * WORLD_TOL), name
    assert wa["object_final_error_mm"]["box_a"] < 20.0, "box_a was delivered"
    assert rb.summary["compiled_planner"] and not ra.summary["compiled_planner"]

    def ops(loop) -> int:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            loop._plan(loop._poses)
        return sum(
            e.name.startswith("aten::") and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
            for e in prof.events()
        )

    eager_ops, compiled_ops = ops(eager), ops(compiled)
    assert compiled_ops < eager_ops / 3, (compiled_ops, eager_ops)
    # the plan's graphs break only at its Warp launches (the IK's iterations, the FK): a new value-dependent branch
    # or numpy value in the planner would add a break here (and run its ops eagerly again)
    explained = torch._dynamo.explain(eager.planner.plan)(eager._poses)
    reasons = [b.reason for b in explained.break_reasons]
    assert all("torch.compiler.disable" in r for r in reasons) and len(reasons) <= 4, reasons


@pytest.mark.slow
def test_a_compiled_planner_that_would_recompile_raises(robot, skin):
    """After the warm-up a step that would need new code (here: the planner's settings changed under it, which the
    compiled code's guards see) raises instead of compiling silently, as it must not inside a CUDA graph's
    capture."""
    spec = make_task("sequential", robot)
    spec.stages = spec.stages[:1]
    loop = ClosedLoop(spec, robot, skin, "dls", 1, "cpu", max_steps=10, compile_planner=True)
    loop.step()
    loop.planner.cfg.push_step *= 2.0
    with pytest.raises(RuntimeError, match="recompil"):
        loop.step()


def test_a_captured_compiled_planner_equals_the_captured_eager_one_on_cuda(robot, skin, device):
    """On CUDA the compiled planner's kernels are captured in the step's CUDA graph with the Warp launches: two
    worlds for 200 steps, captured with the eager and with the compiled planner, move the boxes alike (within
    test_runner's CUDA bound: the scene's atomics sum contact forces in a varying order) and end in the same
    phases. The CPU loop is never captured: nothing to compare there."""
    if not device.startswith("cuda"):
        pytest.skip("a CUDA graph needs a CUDA device")
    spec = make_task("sequential", robot)
    spec.stages = spec.stages[:1]
    runs = []
    for compiled in (False, True):
        loop = ClosedLoop(spec, robot, skin, "dls", 2, device, max_steps=200, compile_planner=compiled)
        assert loop._replay is not None
        runs.append((loop.run(progress=False), loop.planner.phase.cpu()))
    (a, phase_a), (b, phase_b) = runs
    np.testing.assert_allclose(a.log["object_xy"], b.log["object_xy"], atol=5e-4)
    np.testing.assert_array_equal(phase_a, phase_b)
    assert (a.log["scored"] >= 0).any(), "the push phase was reached"
    assert b.summary["captured"] and b.summary["compiled_planner"]
