"""Geometry core: batched SE(3) poses, the 3-DoF map pose, pinhole cameras, the satellite
projection (all :class:`TensorWrapper` subclasses) and geodesy. Torch + numpy, no file I/O."""

from sibcl_fg.geometry.camera import Camera
from sibcl_fg.geometry.geodesy import (
    LocalFrame,
    latlon_to_pixel,
    latlon_to_tile,
    meters_per_pixel,
    oxts_to_poses,
    pixel_to_latlon,
)
from sibcl_fg.geometry.map_pose import (
    MapPose,
    heading_of,
    lateral_longitudinal,
    pose_errors,
    position_error,
    yaw_error,
)
from sibcl_fg.geometry.pose import Pose, wrap_angle
from sibcl_fg.geometry.satellite import J_uv_pose, SatelliteProjection, body_to_sat_uv
from sibcl_fg.geometry.wrapper import TensorWrapper

__all__ = [
    "Camera",
    "J_uv_pose",
    "LocalFrame",
    "MapPose",
    "Pose",
    "SatelliteProjection",
    "TensorWrapper",
    "body_to_sat_uv",
    "heading_of",
    "lateral_longitudinal",
    "latlon_to_pixel",
    "latlon_to_tile",
    "meters_per_pixel",
    "oxts_to_poses",
    "pixel_to_latlon",
    "pose_errors",
    "position_error",
    "wrap_angle",
    "yaw_error",
]
