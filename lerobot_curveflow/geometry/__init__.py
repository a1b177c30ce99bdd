"""SE(3)-canonical point clouds and the equivariant spatio-temporal encoder (paper Sec. III-B, IV-A/B)."""

from lerobot_curveflow.geometry.layout import (
    LayoutSlice,
    from_canonical,
    parse_layout,
    position_mask,
    to_canonical,
)
from lerobot_curveflow.geometry.rotations import (
    gram_schmidt,
    matrix_to_rotation6d,
    random_rotation,
    random_yaw,
    rotation6d_to_matrix,
    yaw_frame,
)

__all__ = [
    "LayoutSlice",
    "from_canonical",
    "gram_schmidt",
    "matrix_to_rotation6d",
    "parse_layout",
    "position_mask",
    "random_rotation",
    "random_yaw",
    "rotation6d_to_matrix",
    "to_canonical",
    "yaw_frame",
]
