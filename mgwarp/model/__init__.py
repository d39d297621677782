"""MorphoGuard model zoo (pure torch): encoders, fusions, backbones, presets, normalisation and loss."""

from mgwarp.model.backbones import BACKBONES
from mgwarp.model.checkpoint import load_model, save_model, save_weights
from mgwarp.model.config import ModelConfig
from mgwarp.model.fusion import FUSIONS
from mgwarp.model.loss import morphoguard_loss
from mgwarp.model.morphoguard import MorphoGuard, build_model
from mgwarp.model.normalization import Normalizer
from mgwarp.model.presets import (
    DEFAULT_PRESET,
    PAPER_N_DOF,
    PAPER_N_POINTS,
    PRESETS,
    SCALE_PRESETS,
    get_preset,
    list_presets,
    scale_parameter_count,
)
from mgwarp.model.profiling import count_parameters, flops_per_sample, format_model_table

__all__ = [
    "BACKBONES",
    "DEFAULT_PRESET",
    "FUSIONS",
    "PAPER_N_DOF",
    "PAPER_N_POINTS",
    "PRESETS",
    "SCALE_PRESETS",
    "ModelConfig",
    "MorphoGuard",
    "Normalizer",
    "build_model",
    "count_parameters",
    "flops_per_sample",
    "format_model_table",
    "get_preset",
    "list_presets",
    "load_model",
    "morphoguard_loss",
    "save_model",
    "save_weights",
    "scale_parameter_count",
]
