"""MorphoGuard model zoo (pure torch): encoders, fusions, backbones, presets, normalisation and loss.

The names below are imported from their submodules on first use, so that ``mgwarp.model.config``,
``mgwarp.model.presets`` and ``mgwarp.model.registry`` (model settings, presets, the names of the building blocks)
load without torch.
"""

from __future__ import annotations

from .._lazy import lazy_exports

#: Public name -> the submodule that defines it.
_SUBMODULE = {
    "BACKBONES": "registry",
    "FUSIONS": "registry",
    "CheckpointError": "checkpoint",
    "check_run_skin": "checkpoint",
    "list_checkpoints": "checkpoint",
    "load_model": "checkpoint",
    "load_model_file": "checkpoint",
    "load_trained_model": "checkpoint",
    "resolve_model_file": "checkpoint",
    "run_skin_path": "checkpoint",
    "save_model": "checkpoint",
    "save_weights": "checkpoint",
    "ModelConfig": "config",
    "morphoguard_loss": "loss",
    "MorphoGuard": "morphoguard",
    "build_model": "morphoguard",
    "Normalizer": "normalization",
    "DEFAULT_PRESET": "presets",
    "PAPER_N_DOF": "presets",
    "PAPER_N_POINTS": "presets",
    "PRESETS": "presets",
    "SCALE_PRESETS": "presets",
    "get_preset": "presets",
    "list_presets": "presets",
    "scale_parameter_count": "presets",
    "count_parameters": "profiling",
    "flops_per_sample": "profiling",
    "format_model_table": "profiling",
}
__all__ = sorted(_SUBMODULE)


__getattr__, __dir__ = lazy_exports(__name__, _SUBMODULE, __all__)
