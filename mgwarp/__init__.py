"""mgwarp: MorphoGuard whole-body control on NVIDIA Warp and Newton.

The names below load their modules (and Newton, Warp) on first use, so that ``import mgwarp`` and the command
line's ``--help`` stay quick.
"""

from __future__ import annotations

from ._lazy import lazy_exports
from .defaults import DEFAULT_SPACING

#: Public name -> the submodule that defines it.
_SUBMODULE = {
    "Robot": "robot",
    "RobotError": "robot",
    "default_robot_path": "robot",
    "Skin": "skin",
    "SkinError": "skin",
    "warp_device": "devices",
}
__all__ = ["DEFAULT_SPACING", *sorted(_SUBMODULE)]
__version__ = "0.1.0"


__getattr__, __dir__ = lazy_exports(__name__, _SUBMODULE, __all__)
