"""mgwarp: MorphoGuard whole-body control on NVIDIA Warp and Newton.

The names below load their modules (and Newton, Warp) on first use, so that ``import mgwarp`` and the command
line's ``--help`` stay quick.
"""

from __future__ import annotations

import importlib
from typing import Any

from .defaults import DEFAULT_SPACING

#: Public name -> the submodule that defines it.
_SUBMODULE = {
    "Robot": "robot",
    "RobotError": "robot",
    "default_robot_path": "robot",
    "Skin": "skin",
    "SkinError": "skin",
}
__all__ = ["DEFAULT_SPACING", *sorted(_SUBMODULE)]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name not in _SUBMODULE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_SUBMODULE[name]}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
