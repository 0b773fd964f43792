"""Perception: a simulated top-down D435 depth camera and the real robot's RGB-D + mask
to point cloud.

  cam = perception.d435()                                   # 640 x 480, 1.1 m up
  depth, mask, overflow = perception.render_depth(cam, vertices, faces)   # JAX
  points, count, overflow = perception.observe(cam, vertices, faces, key)  # [2048, 3]
  points = perception.from_rgbd(depth_u16, mask, intrinsics, cam_to_table)  # host
  arm_depth = perception.render_capsules(cam, p0, p1, radius)   # links in view (observe occluders=)
  seen = perception.visible_points(cam, points)   # bool [N]: the camera's view of a point cloud
"""

from mfjax.perception.camera import Camera, backproject, d435, pixel_rays, project, to_camera, top_down_pose
from mfjax.perception.observe import CameraTrace, nearest_point, observe, sample_masked_points
from mfjax.perception.points import depth_noise_points, point_spacing, visible_points
from mfjax.perception.raster import (FAR, add_depth_noise, depth_noise_sigma, render_capsules, render_depth,
                                     table_depth, tile_for, to_uint16_mm)
from mfjax.perception.record import RECORDING_DIR, record_example
from mfjax.perception.rgbd import (farthest_point_sample, from_rgbd, load_recording, remove_outliers,
                                   voxel_thin)

__all__ = [
    "Camera", "d435", "top_down_pose", "project", "backproject", "pixel_rays", "to_camera",
    "render_depth", "render_capsules", "visible_points", "point_spacing", "depth_noise_points",
    "table_depth", "tile_for", "add_depth_noise", "depth_noise_sigma",
    "to_uint16_mm", "FAR", "observe", "CameraTrace", "nearest_point", "sample_masked_points", "from_rgbd", "load_recording",
    "voxel_thin", "remove_outliers", "farthest_point_sample", "record_example", "RECORDING_DIR",
]
