"""The model's building blocks by name: the one home of the backbone and fusion names.

:class:`~mgwarp.model.config.ModelConfig` checks its ``backbone`` and ``fusion`` against these names and
:class:`~mgwarp.model.MorphoGuard` builds the classes they name; the classes are imported on the first look-up,
so that a config can be validated (and the command line can list the choices) without importing torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping


class Registry(Mapping[str, type]):
    """Name -> class of the classes ``classes`` of ``module``, imported when first looked up.

    Args:
        module: Module holding the classes.
        classes: Name -> class name in ``module``, in the order the names are listed.
    """

    def __init__(self, module: str, classes: dict[str, str]) -> None:
        self.module = module
        self._classes = dict(classes)

    def __getitem__(self, name: str) -> type:
        return getattr(importlib.import_module(self.module), self._classes[name])

    def __iter__(self) -> Iterator[str]:
        return iter(self._classes)

    def __len__(self) -> int:
        return len(self._classes)

    def __contains__(self, name: object) -> bool:
        return name in self._classes

    def __repr__(self) -> str:
        return f"Registry({self.module!r}, {self._classes!r})"


#: Backbone name -> class; every class is built as ``cls(config, reference_points)``.
BACKBONES = Registry(
    "mgwarp.model.backbones",
    {"mlp": "MLPBackbone", "cnn": "CNNBackbone", "transformer": "TransformerBackbone", "gnn": "GNNBackbone"},
)
#: Fusion name -> class; every class is built as ``cls(make_encoder, config)``.
FUSIONS = Registry(
    "mgwarp.model.fusion",
    {
        "additive": "AdditiveFusion",
        "concat": "ConcatFusion",
        "input_concat": "InputConcatFusion",
        "cross": "CrossFusion",
        "film": "FiLMFusion",
        "adaptive_norm": "AdaptiveNormFusion",
    },
)
