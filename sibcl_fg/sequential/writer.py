"""The files of a finished sequential run, written atomically into its folder.

``trajectory.csv`` (lat / lon / yaw of the OXTS/IMU frame, heading convention of the packets,
with sigmas), ``frames.csv`` (per frame: truth, prior, fix, decision and errors in the drive's
local metric frame), ``trajectory_kitti.txt`` / ``trajectory_tum.txt`` (image_02 camera poses
in the local frame whose origin is in ``summary.json``; height, roll and pitch are the IMU's,
they are not estimated) and the truth's ``trajectory_gt_kitti.txt`` / ``trajectory_gt_tum.txt``
(``evo_ape kitti trajectory_gt_kitti.txt trajectory_kitti.txt``), ``summary.json`` and
``config.yaml``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from sibcl_fg.config import save_config, to_dict
from sibcl_fg.eval.trajectory import write_kitti, write_tum
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.pose import Pose
from sibcl_fg.io import atomic_write_text

from .records import (
    TRAJECTORY_COLUMNS,
    WRITTEN_COLUMNS,
    FrameRecord,
    frames_rows,
    stack,
    trajectory_rows,
    write_table,
)
from .summary import SmoothResult


def write_camera_poses(
    out: Path, name: str, poses: np.ndarray, records: list[FrameRecord], T_cam2imu: np.ndarray
) -> None:
    """``<name>_kitti.txt`` and ``<name>_tum.txt``: the camera poses of planar IMU ``poses``
    (N, 3) with the records' IMU height, roll and pitch."""
    T_c2i = Pose.from_4x4(torch.from_numpy(T_cam2imu).double())
    rp = torch.tensor(stack(records, "roll_pitch"), dtype=torch.float64)
    height = torch.tensor([r.height_m for r in records], dtype=torch.float64)
    T_imu = MapPose(torch.from_numpy(poses)).to_se3(rp[:, 0], rp[:, 1], height)
    T = (T_imu @ T_c2i).to_4x4().numpy()
    write_kitti(out / f"{name}_kitti.txt", T)
    write_tum(out / f"{name}_tum.txt", np.array([r.timestamp for r in records]), T)


def write_outputs(result: SmoothResult) -> None:
    """Write every file of ``result`` into ``result.out_dir``."""
    out, records = result.out_dir, result.records
    out.mkdir(parents=True, exist_ok=True)
    est = stack(records, "est")
    online = result.online if result.online is not None else np.full_like(est, np.nan)
    write_table(out / "trajectory.csv", TRAJECTORY_COLUMNS, trajectory_rows(records, result.frame))
    write_table(out / "frames.csv", WRITTEN_COLUMNS, frames_rows(records, online))
    for name, poses in (("trajectory", est), ("trajectory_gt", stack(records, "gt"))):
        write_camera_poses(out, name, poses, records, result.T_cam2imu)
    text = json.dumps(result.summary, indent=2, default=float) + "\n"
    atomic_write_text(out / "summary.json", text)
    save_config(to_dict(result.cfg), out)


__all__ = ["write_camera_poses", "write_outputs"]
