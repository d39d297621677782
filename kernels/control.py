"""Per-world kernels of the closed loop: command guards and limits, gathers, and the metrics of a control step.

Every array is world-first: ``(n_worlds, ...)``; launches are ``dim=(n_worlds, ...)``.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def flag_nonfinite_rows(
    values: wp.array2d[float],  # (n_worlds, n)
    # outputs
    flags: wp.array[int],  # (n_worlds,) set to 1 where a row holds NaN or inf (latched: never cleared here)
):
    e, i = wp.tid()
    if not wp.isfinite(values[e, i]):
        flags[e] = 1


@wp.kernel
def gather_body_transforms(
    body_q: wp.array[wp.transform],  # (body_count,)
    index: wp.array2d[int],  # (n_worlds, n_objects) body of each object
    # outputs
    out: wp.array2d[wp.transform],  # (n_worlds, n_objects)
):
    e, i = wp.tid()
    out[e, i] = body_q[index[e, i]]


@wp.kernel
def gather_points(
    points: wp.array2d[wp.vec3],  # (n_worlds, n_points) [m]
    index: wp.array[int],  # (k,)
    # outputs
    out: wp.array2d[wp.vec3],  # (n_worlds, k) [m]
):
    e, k = wp.tid()
    out[e, k] = points[e, index[k]]


@wp.kernel
def clamp_rows(
    q: wp.array2d[float],  # (n_worlds, n_dof)
    lower: wp.array[float],  # (n_dof,)
    upper: wp.array[float],
    # outputs
    out: wp.array2d[float],  # (n_worlds, n_dof)
):
    e, i = wp.tid()
    out[e, i] = wp.clamp(q[e, i], lower[i], upper[i])


@wp.kernel
def limit_joint_step(
    q: wp.array2d[float],  # (n_worlds, n_dof) current configuration
    q_want: wp.array2d[float],  # (n_worlds, n_dof) the controller's raw next configuration
    lower: wp.array[float],  # (n_dof,)
    upper: wp.array[float],
    max_step: float,  # largest joint change per control step [rad or m]
    # outputs
    out: wp.array2d[float],  # (n_worlds, n_dof)
):
    e, i = wp.tid()
    step = wp.clamp(q_want[e, i] - q[e, i], -max_step, max_step)
    out[e, i] = wp.clamp(q[e, i] + step, lower[i], upper[i])


def launch_flag_nonfinite_rows(values: wp.array, flags: wp.array) -> None:
    """``flags[e] = 1`` for every row ``e`` of ``values`` ``(n_worlds, n)`` holding NaN or inf."""
    wp.launch(flag_nonfinite_rows, dim=values.shape, inputs=[values], outputs=[flags], device=values.device)


def launch_gather_body_transforms(body_q: wp.array, index: wp.array, out: wp.array) -> None:
    """``out[e, i] = body_q[index[e, i]]``: the pose of every world's objects."""
    wp.launch(gather_body_transforms, dim=index.shape, inputs=[body_q, index], outputs=[out], device=out.device)


def launch_gather_points(points: wp.array, index: wp.array, out: wp.array) -> None:
    """``out[e, k] = points[e, index[k]]``."""
    wp.launch(gather_points, dim=out.shape, inputs=[points, index], outputs=[out], device=out.device)


def launch_clamp_rows(q: wp.array, lower: wp.array, upper: wp.array, out: wp.array) -> None:
    """``out = clamp(q, lower, upper)`` per joint."""
    wp.launch(clamp_rows, dim=q.shape, inputs=[q, lower, upper], outputs=[out], device=q.device)


def launch_limit_joint_step(
    q: wp.array, q_want: wp.array, lower: wp.array, upper: wp.array, max_step: float, out: wp.array
) -> None:
    """``out = clamp(q + clamp(q_want - q, ±max_step), lower, upper)``: the per-step joint limit of a command."""
    wp.launch(
        limit_joint_step,
        dim=q.shape,
        inputs=[q, q_want, lower, upper, float(max_step)],
        outputs=[out],
        device=q.device,
    )
