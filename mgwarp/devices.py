"""One meaning of ``device`` across mgwarp: every public class and function that takes a ``device`` accepts a
string (``"cpu"``, ``"cuda:0"``, ``"cuda"``), a ``torch.device`` or a Warp device, and normalises it here.

Warp's own ``wp.get_device`` rejects a ``torch.device``; :func:`warp_device` takes all three. Code that needs the
torch side converts the normalised name with ``wp.device_to_torch``.
"""

from __future__ import annotations

from typing import Any


def warp_device(device: Any) -> str:
    """The Warp device name (``"cpu"``, ``"cuda:0"``) of ``device``: a string, a ``torch.device`` or a Warp device
    (``"cuda"``: Warp's current CUDA device; ``torch.device("cuda")``, which names no index: ``"cuda:0"``).

    Raises:
        ValueError: a device Warp does not know here (e.g. ``"cuda:0"`` on a machine without a GPU), naming it.
    """
    import warp as wp

    if type(device).__module__.startswith("torch"):
        device = str(device)
        if device == "cuda":
            device = "cuda:0"
    try:
        return str(wp.get_device(device))
    except (ValueError, RuntimeError) as exc:
        raise ValueError(
            f"device {device!r} is not available here ({exc}); devices are strings such as 'cpu' or 'cuda:0', "
            "torch devices or Warp devices"
        ) from None
