"""Task layer: baselines, the modified virtual structure and obstacle geometry (numpy/scipy only).

See :mod:`nmm_envs.task.baseline`, :mod:`nmm_envs.task.virtual_structure` and
:mod:`nmm_envs.task.geometry` for conventions (units, shapes, signs).
"""

from .baseline import (
    MAX_TURN_DEG,
    Baseline,
    BaselineState,
    FunctionBaseline,
    PiecewiseLinearBaseline,
    PolylineBaseline,
    example_a_baseline,
    example_b_baseline,
)
from .geometry import (
    Boxes,
    FormationLike,
    box_signed_distance,
    detect_obstacles,
    disc_overlaps_box,
    points_near_boxes,
    predict_detections,
)
from .virtual_structure import (
    FormationTransform,
    PathParameterUpdate,
    ReferenceState,
    VirtualStructure,
    as_scale_matrix,
    reference_nodes,
    rotation,
    transform_scale,
    update_path_parameter,
)

__all__ = [
    "MAX_TURN_DEG",
    "Baseline",
    "BaselineState",
    "Boxes",
    "FormationLike",
    "FormationTransform",
    "FunctionBaseline",
    "PathParameterUpdate",
    "PiecewiseLinearBaseline",
    "PolylineBaseline",
    "ReferenceState",
    "VirtualStructure",
    "as_scale_matrix",
    "box_signed_distance",
    "detect_obstacles",
    "disc_overlaps_box",
    "example_a_baseline",
    "example_b_baseline",
    "points_near_boxes",
    "predict_detections",
    "reference_nodes",
    "rotation",
    "transform_scale",
    "update_path_parameter",
]
