"""The paper's model-recommendation studies: each one's variants (a preset plus ModelConfig overrides, the baseline
first) and the numbers the paper prints for them; and the width shrink of a tiny sweep."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mgwarp.model import DEFAULT_PRESET, SCALE_PRESETS, ModelConfig, get_preset

#: Narrowest width :func:`shrink_config` leaves.
MIN_WIDTH = 4


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of a study: a preset plus ModelConfig overrides.

    Attributes:
        name: Folder name under ``OUT/<study>/``.
        label: Row label of the table.
        preset: Base preset (:data:`mgwarp.model.PRESETS`).
        overrides: ModelConfig fields set on top of the preset.
    """

    name: str
    label: str
    preset: str
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)

    def model_config(self, n_points: int, n_dof: int, shrink: int = 1, knn: int | None = None) -> ModelConfig:
        """The variant's config for ``n_points`` MPs and ``n_dof`` joints, widths divided by ``shrink``, and
        ``knn`` neighbours for a gnn backbone (None: the preset's)."""
        config = dataclasses.replace(get_preset(self.preset, n_points, n_dof), **self.overrides)
        if knn is not None and config.backbone == "gnn":
            config = dataclasses.replace(config, knn=knn)
        return shrink_config(config, shrink)


@dataclasses.dataclass(frozen=True)
class Study:
    """A model-recommendation study: its variants (the baseline first) and the paper's table.

    Attributes:
        name: ``backbone``, ``scale`` or ``fusion``.
        title: Caption of the table.
        variants: Rows in table order; ``variants[0]`` is the baseline.
        paper: The paper's rows: label -> (Val Loss, Val Std, Rel Improvement (%), p-value, Sig), as printed.
        paper_note: Where the paper's numbers come from.
    """

    name: str
    title: str
    variants: tuple[Variant, ...]
    paper: dict[str, tuple[str, ...]]
    paper_note: str

    @property
    def baseline(self) -> Variant:
        return self.variants[0]


def _scale_label(preset: str) -> str:
    size, params = preset.split("_")
    return f"Scale {size.capitalize()} {params.upper()}"


STUDIES: dict[str, Study] = {
    "backbone": Study(
        "backbone",
        "Backbone comparison (baseline: MLP)",
        (
            Variant("mlp", "MLP", "mlp_1_5m"),
            Variant("cnn", "CNN", "cnn_resnet18"),
            Variant("transformer", "Transformer", "transformer_6x512"),
            Variant("gnn", "GNN", "gnn_gat4x128"),
        ),
        {
            "MLP": ("0.0396", "0.0169", "0.00", "—", "—"),
            "CNN": ("> 0.046", "n/r", "−16.98 … −18.37", "0.0864", "ns"),
            "Transformer": ("> 0.046", "n/r", "−16.98 … −18.37", "n/r", "ns"),
            "GNN": ("> 0.046", "n/r", "−16.98 … −18.37", "n/r", "ns"),
        },
        "The paper gives no results table for the backbones, only its text (Sec. 'Comparative Study of "
        "Backbones'): MLP 0.0396 (std 0.0169 'across training epochs'), the others above 0.046 with relative "
        "improvements of −16.98 % to −18.37 % (not given per backbone), only CNN with p = 0.0864. n/r = not "
        "reported.",
    ),
    "scale": Study(
        "scale",
        "Model scale comparison (baseline: small_5m)",
        tuple(Variant(p, _scale_label(p), p) for p in SCALE_PRESETS),
        {
            "Scale Small 5M": ("0.0292", "0.0229", "0.00", "nan", "ns"),
            "Scale Medium 10M": ("0.0178", "0.0208", "39.02", "0.0204", "*"),
            "Scale Medium 25M": ("**0.0116**", "0.0151", "60.27", "0.0204", "*"),
            "Scale Large 50M": ("0.0096", "0.0127", "67.18", "0.0257", "*"),
            "Scale Large 100M": ("0.0095", "0.0120", "67.50", "0.0291", "*"),
            "Scale Xlarge 200M": ("0.0104", "0.0133", "64.36", "0.0234", "*"),
        },
        "Table 'Model Scale Comparison Results'; the paper marks 25M as its choice (bold), although 50M and "
        "100M have lower losses.",
    ),
    "fusion": Study(
        "fusion",
        f"Fusion comparison (baseline: additive; backbone {DEFAULT_PRESET})",
        (
            Variant("additive", "Additive", DEFAULT_PRESET, {"fusion": "additive"}),
            Variant("concat", "Concat", DEFAULT_PRESET, {"fusion": "concat"}),
            Variant("input_concat", "Input Concat", DEFAULT_PRESET, {"fusion": "input_concat"}),
            Variant("film", "Parallel Branch (FiLM)", DEFAULT_PRESET, {"fusion": "film"}),
            Variant("adaptive_norm", "Adaptive Norm", DEFAULT_PRESET, {"fusion": "adaptive_norm"}),
            Variant("cross", "Cross (outer product)", DEFAULT_PRESET, {"fusion": "cross"}),
        ),
        {
            "Additive": ("**0.0159**", "0.0211", "0.00", "—", "—"),
            "Concat": ("0.0232", "0.0248", "−45.81", "0.1112", ""),
            "Input Concat": ("0.0171", "0.0230", "−7.86", "0.2473", ""),
            "Parallel Branch (FiLM)": ("0.0321", "0.0218", "−102.05", "0.0407", "*"),
            "Adaptive Norm": ("0.0178", "0.0229", "−11.90", "0.1015", ""),
            "Cross (outer product)": ("—", "—", "—", "—", "—"),
        },
        "Table 'Fusion Method Comparison Results' (five methods; the cross/outer-product fusion of the text is "
        "not in it).",
    ),
}


def shrink_config(config: ModelConfig, factor: int) -> ModelConfig:
    """``config`` with every width divided by ``factor`` (at least :data:`MIN_WIDTH`).

    ``width``, ``encoder_hidden`` and ``hidden_dims`` shrink; depths, heads, kernel size, k-NN, patch size and
    the cross rank stay. A transformer width is rounded up to a multiple of its heads.
    """
    if factor == 1:
        return config

    def div(value: int) -> int:
        return max(MIN_WIDTH, round(value / factor))

    width = div(config.width)
    if config.backbone == "transformer":
        width = config.heads * math.ceil(width / config.heads)
    hidden = div(config.encoder_hidden) if config.encoder_hidden else 0
    return dataclasses.replace(
        config, width=width, encoder_hidden=hidden, hidden_dims=tuple(div(d) for d in config.hidden_dims)
    )
