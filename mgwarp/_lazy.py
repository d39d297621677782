"""Lazy package exports: a package's public names load their submodule on first use (PEP 562), so that importing
the package itself stays light (``mgwarp --help`` imports neither Newton, Warp nor torch)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable
from typing import Any


def lazy_exports(
    package: str, submodules: dict[str, str], public: Iterable[str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``name`` in ``submodules`` is imported from
    ``package.submodules[name]`` when first looked up and then kept in the package's namespace."""
    namespace = sys.modules[package].__dict__
    public = list(public)

    def __getattr__(name: str) -> Any:
        if name not in submodules:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{submodules[name]}"), name)
        namespace[name] = value  # later look-ups skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *public})

    return __getattr__, __dir__
