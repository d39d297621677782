"""Saving and loading a MorphoGuard (weights, normaliser and config) as one safetensors file, and loading a
trained one for inference from what a training run wrote (``mgwarp.train``'s run directory)::

    RUN/config.json, RUN/skin.npz               the run's settings and the skin the model was trained for
    RUN/checkpoints/epoch_0003/model.safetensors   a checkpoint's model file

Nothing here imports training code.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from mgwarp.fileio import apply_default_mode
from mgwarp.model.config import ModelConfig
from mgwarp.model.morphoguard import MorphoGuard

if TYPE_CHECKING:
    from mgwarp.skin import Skin

_CHECKPOINT_NAME = re.compile(r"epoch_(\d{4,})")


class CheckpointError(ValueError):
    """A checkpoint or run directory is unreadable, incomplete or does not match the requested run."""


def save_model(model: MorphoGuard, path: str | Path, skin: Skin | None = None) -> None:
    """Writes the state dict (normaliser and gnn graph included) with the config as JSON metadata; with ``skin``
    (the skin it is trained for), also the skin's and robot's fingerprints and the joint order, checked by
    :func:`check_run_skin` wherever the file goes (see :func:`model_skin_metadata`)."""
    save_weights(model.state_dict(), model.config, path, skin)


def save_weights(
    state_dict: dict[str, torch.Tensor], config: ModelConfig, path: str | Path, skin: Skin | None = None
) -> None:
    """:func:`save_model` from a state dict (e.g. a copy kept on the device) and its model's config."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in state_dict.items()}
    metadata = {"config": json.dumps(config.to_dict())}
    if skin is not None:
        metadata["skin"] = json.dumps(
            {
                "points_fingerprint": skin.points_fingerprint(),
                "n_points": skin.n_points,
                "robot_fingerprint": skin.robot_fingerprint,
            }
        )
    save_file(tensors, str(path), metadata=metadata)
    apply_default_mode(path)  # safetensors creates the file 0600 whatever the umask


def model_skin_metadata(path: str | Path) -> dict | None:
    """The skin a model file was saved for (``points_fingerprint``, ``n_points``, ``robot_fingerprint``), or None
    for a file saved without one (older files, or ``save_model`` without ``skin``)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        return json.loads(metadata["skin"]) if "skin" in metadata else None
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable MorphoGuard model ({type(exc).__name__}: {exc})") from exc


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


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint folders of a run, oldest first."""
    root = Path(run_dir) / "checkpoints"
    found = [p for p in root.glob("epoch_*") if p.is_dir() and _CHECKPOINT_NAME.fullmatch(p.name)]
    return sorted(found, key=lambda p: int(p.name.split("_")[1]))


def resolve_model_file(path: str | Path) -> Path:
    """The model file behind ``path``: a ``.safetensors`` file, a checkpoint folder, or a run directory (its
    newest checkpoint).

    Raises:
        FileNotFoundError: Nothing loadable at ``path``.
    """
    path = Path(path)
    if path.is_file():
        return path
    if (path / "model.safetensors").is_file():
        return path / "model.safetensors"
    checkpoints = list_checkpoints(path)
    if checkpoints:
        return checkpoints[-1] / "model.safetensors"
    raise FileNotFoundError(f"no model at {path}: expected a .safetensors file, a checkpoint folder or a run directory")


def load_model_file(path: str | Path, device: str = "cpu") -> MorphoGuard:
    """:func:`load_model` of the file ``path``, with a missing file as FileNotFoundError and an unreadable one as
    :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    try:
        return load_model(path, device=str(device))
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable MorphoGuard model ({type(exc).__name__}: {exc})") from exc


def load_trained_model(path: str | Path, device: str = "cpu") -> MorphoGuard:
    """The model behind ``path`` (see :func:`resolve_model_file`), in eval mode on ``device``.

    Raises:
        FileNotFoundError: Nothing loadable at ``path``.
        CheckpointError: The model file is truncated or corrupt (the message names it).
    """
    return load_model_file(resolve_model_file(path), device)


def run_skin_path(path: str | Path) -> str | None:
    """The skin of a model: ``MODEL.skin.npz`` beside a model file ``MODEL.safetensors`` (a model shipped alone),
    else the skin.npz of the run directory holding ``path`` (a run, checkpoint or model file), if any."""
    beside = Path(path).with_suffix(".skin.npz")
    if Path(path).suffix == ".safetensors" and beside.is_file():
        return str(beside)
    for folder in (Path(path), *Path(path).parents)[:4]:
        if (folder / "skin.npz").is_file() and (folder / "config.json").is_file():
            return str(folder / "skin.npz")
    return None


def check_run_skin(checkpoint: str | Path, skin: Skin) -> None:
    """Raises SkinError if ``skin`` is not the skin the model behind ``checkpoint`` (a run, checkpoint or model
    file) was trained for: the fingerprint in the model file's metadata (:func:`save_model` with ``skin``), and
    the skin.npz of its training run or ``MODEL.skin.npz`` beside it, must match ``skin``'s MPs (count, ids,
    links and local positions, in order): the model reads its i-th input as the i-th MP of its own skin. A model
    file with none of these (saved without a skin, outside a run directory) cannot be checked."""
    from mgwarp.skin import SkinError

    given = skin.source or "the given skin"
    saved = run_skin_path(checkpoint)  # the run's skin.npz or MODEL.skin.npz: the more telling comparison first
    if saved is not None and not (skin.source and Path(skin.source).resolve() == Path(saved).resolve()):
        difference = type(skin).load(saved).point_difference(skin)
        if difference is not None:
            raise SkinError(
                f"{given} is not the skin {checkpoint} was trained for ({saved}): {difference}; use {saved} (or a "
                "dataset made with it), or a model trained for this skin"
            )
    try:
        model_file = resolve_model_file(checkpoint)
    except FileNotFoundError:
        model_file = None
    meta = model_skin_metadata(model_file) if model_file is not None else None
    if meta is not None and meta.get("points_fingerprint") != skin.points_fingerprint():
        same = meta.get("n_points") == skin.n_points and meta.get("robot_fingerprint") == skin.robot_fingerprint
        raise SkinError(
            f"{given} is not the skin {model_file} was trained for (skin fingerprint {meta.get('points_fingerprint')}"
            f", {meta.get('n_points')} MPs; this skin: {skin.points_fingerprint()}, {skin.n_points} MPs"
            + ("; the same count on the same robot: other MPs or the same MPs in another order" if same else "")
            + "); use the skin (or a dataset made with it) the model was trained with"
        )
