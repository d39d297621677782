"""The Newton scene: ``SceneConfig``, the objects on the table, and one ``Scene`` of ``n_worlds`` worlds."""

from .config import ObjectSpec, SceneConfig, SceneError
from .scene import Scene, StepInfo

__all__ = ["ObjectSpec", "Scene", "SceneConfig", "SceneError", "StepInfo"]
