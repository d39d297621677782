"""Saving and loading a MorphoGuard (weights, normaliser and config) as one safetensors file."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from mgwarp.fileio import apply_default_mode
from mgwarp.model.config import ModelConfig
from mgwarp.model.morphoguard import MorphoGuard


def save_model(model: MorphoGuard, path: str | Path) -> None:
    """Writes the state dict (normaliser and gnn graph included) with the config as JSON metadata."""
    save_weights(model.state_dict(), model.config, path)


def save_weights(state_dict: dict[str, torch.Tensor], config: ModelConfig, path: str | Path) -> None:
    """:func:`save_model` from a state dict (e.g. a copy kept on the device) and its model's config."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in state_dict.items()}
    save_file(tensors, str(path), metadata={"config": json.dumps(config.to_dict())})
    apply_default_mode(path)  # safetensors creates the file 0600 whatever the umask


def load_model(path: str | Path, device: str = "cpu") -> MorphoGuard:
    """Rebuilds a model written by :func:`save_model`, in eval mode on ``device``.

    Raises:
        ValueError: The file has no (valid) MorphoGuard config.
    """
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata() or {}
    if "config" not in metadata:
        raise ValueError(f"{path} has no MorphoGuard config metadata")
    config = ModelConfig.from_dict(json.loads(metadata["config"]))
    tensors = load_file(str(path))
    model = MorphoGuard(config, tensors.get("backbone.reference_points"))
    model.load_state_dict(tensors)
    return model.to(device).eval()
