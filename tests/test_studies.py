"""mgwarp.studies.learned's task variants: each changes one thing of a shipped task, as its docstring says."""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp.studies.learned import VARIANTS, task_variant


def test_task_variants_change_one_thing_each(robot):
    from mgwarp.control.tasks import make_task

    for task in ("sequential", "simultaneous"):
        base = make_task(task, robot)

        shifted = task_variant(make_task(task, robot), "shift", robot)
        for a, b in zip(base.objects, shifted.objects, strict=True):
            assert np.allclose(np.subtract(b.position[:2], a.position[:2]), [0.02, -0.02]) and b.size == a.size
        for a, b in zip(base.stages, shifted.stages, strict=True):
            moved = [np.subtract(q.target, p.target) for p, q in zip(a, b, strict=True)]
            assert np.allclose(moved, [[0.02, -0.02]] * len(a))
        assert np.array_equal(shifted.q0, base.q0)

        small = task_variant(make_task(task, robot), "small", robot)
        for a, b in zip(base.objects, small.objects, strict=True):
            if a.kind == "box":  # 7 cm sides become 6 cm, a 12 cm side stays
                assert b.size == tuple(0.06 if s == 0.07 else s for s in a.size)
            else:  # the cylinder's radius
                assert b.size == (0.03, *a.size[1:])
            assert b.position == a.position

        lo, hi = robot.joint_limits.T
        for name, sigma in (("start_s1", 0.1), ("wide_s2", 0.3)):
            moved = task_variant(make_task(task, robot), name, robot)
            again = task_variant(make_task(task, robot), name, robot)
            dq = moved.q0 - base.q0
            assert np.array_equal(moved.q0, again.q0)  # seeded by the name
            assert np.all((lo - 1e-6 <= moved.q0) & (moved.q0 <= hi + 1e-6)) and 0 < np.abs(dq).max() < 6 * sigma
            assert moved.objects == base.objects
    assert len(set(VARIANTS)) == 6
    with pytest.raises(ValueError, match="unknown variant 'tall'; variants are start_s1"):
        task_variant(make_task("sequential", robot), "tall", robot)
