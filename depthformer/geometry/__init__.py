"""Camera geometry shared by every part of the library (docs/design.md: geometry).

Conventions, fixed here once:

* pixel centres sit at integer ``(u, v)``, ``u`` along the width;
* ``K`` is 3×3 in pixels of the image it belongs to;
* ``T_ctx_tgt`` (4×4) maps a point in the target camera frame into the context camera frame;
* depth is z-depth in metres; a projection with ``z <= MIN_PROJECTED_DEPTH`` is invalid.
"""

from depthformer.geometry.bins import depth_bins
from depthformer.geometry.camera import flip_intrinsics, resize_intrinsics, scale_intrinsics
from depthformer.geometry.projection import (
    MIN_PROJECTED_DEPTH,
    VALIDITY_TOLERANCE_PX,
    backproject,
    in_view_mask,
    infinity_parallax,
    nearest_depth_map,
    pixel_grid,
    pixel_to_grid,
    project,
    reproject,
    transform_points,
)
from depthformer.geometry.transforms import (
    axis_angle_to_matrix,
    euler_to_matrix,
    invert_se3,
    matrix_to_axis_angle,
    matrix_to_euler,
    pose_vector_to_matrix,
)
from depthformer.geometry.warp import inverse_warp

__all__ = [
    "MIN_PROJECTED_DEPTH",
    "VALIDITY_TOLERANCE_PX",
    "axis_angle_to_matrix",
    "backproject",
    "depth_bins",
    "euler_to_matrix",
    "flip_intrinsics",
    "in_view_mask",
    "infinity_parallax",
    "nearest_depth_map",
    "inverse_warp",
    "invert_se3",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "pixel_grid",
    "pixel_to_grid",
    "pose_vector_to_matrix",
    "project",
    "reproject",
    "resize_intrinsics",
    "scale_intrinsics",
    "transform_points",
]
