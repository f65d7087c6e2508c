"""The belief engine: a particle filter over object shapes updated by CLASP projection (DESIGN §3).

A plain library (numpy arrays and torch tensors in, no web imports). The service converts wire schemas at its
boundary and calls `SceneBelief`.
"""

from server.belief.methods import METHODS, MethodSpec, get_method
from server.belief.metrics import chamfer, chamfer_grids, chamfer_paper, chamfer_scene, iou
from server.belief.projection import PRESETS, ProjectionSettings, make_settings, project, settings_for_model
from server.belief.scene import ObjectInput, SceneBelief, UpdateResult, VoxelMismatch
from server.belief.state import WorkLimitExceeded

__all__ = [
    "METHODS",
    "PRESETS",
    "MethodSpec",
    "ObjectInput",
    "ProjectionSettings",
    "SceneBelief",
    "UpdateResult",
    "VoxelMismatch",
    "WorkLimitExceeded",
    "chamfer",
    "chamfer_grids",
    "chamfer_paper",
    "chamfer_scene",
    "get_method",
    "iou",
    "make_settings",
    "project",
    "settings_for_model",
]
