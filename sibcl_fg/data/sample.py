"""The typed sample every dataset delivers, and its batching.

Frames and the 3-DoF pose (CONVENTIONS.md):

* The satellite crop is north-up; its georeference is `sat_proj` (metres per pixel `gamma` and
  the pixel `c` of the crop's reference point) plus `sat_center_latlon`, the lat/lon of that
  reference point. The local metric frame of a sample is ENU (x east, y north, z up) in
  scaled-Mercator metres with scale cos(lat of the reference point) and origin at the reference
  point, so that satellite pixels are exactly affine in it: u = x / gamma + c_u,
  v = -y / gamma + c_v.
* `pose_gt` / `pose_init` are `MapPose`s (east, north, yaw) of the IMU (OXTS) frame in that
  local frame; yaw is the OXTS heading (0 = east, counter-clockwise). Roll and pitch stay at
  their GPS/IMU values (`roll_pitch`), the height is irrelevant to the orthographic projection.
* `points_cam` are LiDAR points in the camera frame (x right, y down, z forward).
  A point maps to the satellite as
  p_level = Ry(pitch) Rx(roll) T_cam2imu p_cam, xy_enu = Rz(yaw) p_level[:2] + (east, north).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import torch

from sibcl_fg.geometry.camera import Camera
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.pose import Pose, euler_zyx_to_R
from sibcl_fg.geometry.satellite import SatelliteProjection
from sibcl_fg.geometry.wrapper import TensorWrapper


@dataclass
class Sample:
    """One ground frame with its LiDAR points, satellite crop and poses (leading dims = batch)."""

    image: torch.Tensor  # (3, H, W) float32 RGB in [0, 1]
    camera: Camera  # intrinsics of `image` (after any resize)
    points_cam: torch.Tensor  # (N, 3) m, sampled valid LiDAR points in the camera frame
    points_mask: torch.Tensor  # (N,) bool, False for padding when fewer valid points exist
    satellite: torch.Tensor  # (3, S, S) float32 RGB in [0, 1], north-up
    sat_proj: SatelliteProjection  # gamma (m/px) and reference pixel of `satellite`
    sat_center_latlon: torch.Tensor  # (2,) deg, lat/lon of the reference pixel
    T_cam2imu: Pose  # camera -> IMU (OXTS) frame, from the calibration
    roll_pitch: torch.Tensor  # (2,) rad, IMU roll and pitch from the OXTS packet
    pose_gt: MapPose  # true IMU pose in the sample's local frame
    pose_init: MapPose  # the coarse prior the localizer starts from
    timestamp: torch.Tensor  # () s, POSIX time of the frame
    ids: dict[str, Any] = field(default_factory=dict)  # dataset, drive, frame, split line ...

    @property
    def R_imu2level(self) -> torch.Tensor:
        """R_imu2level = Ry(pitch) Rx(roll): levels the IMU frame (yaw removed), (..., 3, 3)."""
        zero = torch.zeros_like(self.roll_pitch[..., 0])
        return euler_zyx_to_R(self.roll_pitch[..., 0], self.roll_pitch[..., 1], zero)

    def points_level(self) -> torch.Tensor:
        """(..., N, 3) points in the levelled IMU frame: the solver's fixed 3-D input."""
        p_imu = self.T_cam2imu.transform(self.points_cam)
        return p_imu @ self.R_imu2level.transpose(-1, -2)

    def T_cam2enu(self, pose: MapPose | None = None) -> Pose:
        """Camera pose in the local frame for `pose` (default: the true pose); height 0."""
        pose = self.pose_gt if pose is None else pose
        T_imu2enu = pose.to_se3(self.roll_pitch[..., 0], self.roll_pitch[..., 1], 0.0)
        return T_imu2enu @ self.T_cam2imu

    def to(self, device: torch.device | str) -> Sample:
        """A copy with every tensor and geometry wrapper on ``device`` (``ids`` shared)."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor | TensorWrapper):
                v = v.to(device)
            kw[f.name] = v
        return Sample(**kw)


def _stack(values: list[Any]) -> Any:
    first = values[0]
    if isinstance(first, torch.Tensor):
        return torch.stack(values)
    for cls in (Camera, SatelliteProjection, Pose, MapPose):
        if isinstance(first, cls):
            return cls(torch.stack([v.data for v in values]))
    if isinstance(first, dict):
        return {k: [v[k] for v in values] for k in first}
    return values


def collate_samples(samples: list[Sample]) -> Sample:
    """Stack samples into one batched Sample (all must share image, crop and point sizes)."""
    if not samples:
        raise ValueError("collate_samples: empty list")
    return Sample(**{f.name: _stack([getattr(s, f.name) for s in samples]) for f in fields(Sample)})
