"""Pure camera and pose maths (imports nothing else of ours). See :mod:`.camera` for conventions."""

from .camera import (
    OPEN3D_PIXEL_OFFSET,
    K_33_to_44,
    backproject,
    camera_rays,
    crop_intrinsics,
    flip_intrinsics_horizontal,
    invert_intrinsics,
    pixel_grid,
    pixels_to_grid_sample,
    project,
    resize_intrinsics,
    sample_at_pixels,
    scale_intrinsics,
    transform_points,
    unit_vectors,
)
from .distortion import (
    LensDistortion,
    Remap,
    distort_pixels,
    monotonic_radius,
    remap_bilinear,
    remap_nearest,
    undistort_pixels,
    undistortion_map,
)
from .resize import aspect_size, resize_nearest
from .normals import face_camera, normals_from_depth, normals_from_points, sobel_gradients, valid_sobel_mask
from .planes import depth_to_plane_index, log_depth_planes, subplane_argmax
from .poses import (
    GL_TO_CV_44,
    absolute_trajectory_error_np,
    umeyama_sim3_np,
    flip_pose_horizontal,
    invert_pose,
    opengl_to_opencv_pose_np,
    pose_distance,
    pose_distance_np,
    pose_from_tq_np,
    quaternion_to_matrix_np,
    relative_pose,
    rigidity_error,
)
from .registration import intrinsics_pixel_map, register_depth
from .warping import plane_sweep_grid, plane_sweep_warp, project_plane_points
from .windows import box_mean, box_sum, box_sum_valid, window_mean_var, window_zncc

__all__ = [name for name in dir() if not name.startswith("_")]
