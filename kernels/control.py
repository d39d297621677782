"""Per-world kernels of the scene: the guard on non-finite commands and the gather of the objects' poses.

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


def launch_flag_nonfinite_rows(values: wp.array, flags: wp.array) -> None:
    """``flags[e] = 1`` for every row ``e`` of ``values`` ``(n_worlds, n)`` holding NaN or inf."""
    wp.launch(flag_nonfinite_rows, dim=values.shape, inputs=[values], outputs=[flags], device=values.device)


def launch_gather_body_transforms(body_q: wp.array, index: wp.array, out: wp.array) -> None:
    """``out[e, i] = body_q[index[e, i]]``: the pose of every world's objects."""
    wp.launch(gather_body_transforms, dim=index.shape, inputs=[body_q, index], outputs=[out], device=out.device)
