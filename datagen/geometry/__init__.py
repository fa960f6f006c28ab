"""Shared geometry: boxes, cameras, overlaps, gravity. One implementation, used everywhere.

Frames and units follow ARCHITECTURE.md (camera frame x right, y down, z forward, metres; pixel
centres at integer coordinates; boxes as center / (W, H, L) / R_cam).
"""

from datagen.geometry.boxes import (
    BOX_EDGES,
    BOX_FACES,
    UNIT_CORNERS,
    Box3D,
    box_corners,
    canonicalize,
    corners_to_box,
    from_10d,
    local_extents,
    matrix_to_quat,
    quat_to_matrix,
    rot_y,
    to_10d,
    yaw_of,
)
from datagen.geometry.camera import (
    ProjectedBoxes,
    backproject_depth,
    clip_boxes_xyxy,
    default_intrinsics,
    image_rect_xyxy,
    project_boxes,
    project_points,
    scale_boxes_xyxy,
    scale_intrinsics,
)
from datagen.geometry.gravity import (
    fit_ground_plane_ransac,
    gravity_aligned_frame,
    gravity_from_roll_pitch,
    roll_pitch_from_gravity,
    upright_rotation,
    yaw_about_gravity,
)
from datagen.geometry.iou import (
    box_volume,
    giou_2d,
    intersection_volume_3d,
    iou_2d,
    iou_2d_matrix,
    iou_3d,
    iou_3d_matrix,
)

__all__ = [
    "BOX_EDGES",
    "BOX_FACES",
    "UNIT_CORNERS",
    "Box3D",
    "ProjectedBoxes",
    "backproject_depth",
    "box_corners",
    "box_volume",
    "canonicalize",
    "clip_boxes_xyxy",
    "corners_to_box",
    "default_intrinsics",
    "fit_ground_plane_ransac",
    "from_10d",
    "giou_2d",
    "gravity_aligned_frame",
    "gravity_from_roll_pitch",
    "image_rect_xyxy",
    "intersection_volume_3d",
    "iou_2d",
    "iou_2d_matrix",
    "iou_3d",
    "iou_3d_matrix",
    "local_extents",
    "matrix_to_quat",
    "project_boxes",
    "project_points",
    "quat_to_matrix",
    "roll_pitch_from_gravity",
    "rot_y",
    "scale_boxes_xyxy",
    "scale_intrinsics",
    "to_10d",
    "upright_rotation",
    "yaw_about_gravity",
    "yaw_of",
]
