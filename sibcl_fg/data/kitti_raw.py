"""KITTI raw drives: paths, the readers of one frame's files, a drive and sequential access.

Layout (REFERENCE.md): ``raw_data/<date>/<date>_drive_<NNNN>_sync/{image_02/data/*.png,
velodyne_points/data/*.bin, oxts/data/*.txt}`` with ``timestamps.txt`` beside each ``data``
folder and the day's calibration ``raw_data/<date>/calib_*.txt``. ``root`` may be
``raw_data`` itself or its parent.

Every missing or malformed input raises :class:`DataError` naming the file and what was
expected; sequential iteration (:class:`KittiSequence`) instead skips a broken frame with a
warning and records it in ``.skipped``. The KITTI-CVL dataset built on these drives is
:mod:`sibcl_fg.data.kitti`, which re-exports the public names.
"""

from __future__ import annotations

import logging
import math
import re
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from sibcl_fg.data.calib import KittiCalib, read_kitti_calib
from sibcl_fg.data.oxts import N_OXTS_FIELDS, DataError, read_oxts_packet, read_timestamps
from sibcl_fg.geometry.geodesy import LocalFrame, oxts_to_poses

log = logging.getLogger(__name__)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SENSORS = {"image_02": "image_02", "velodyne": "velodyne_points", "oxts": "oxts"}


# --------------------------------------------------------------------------- paths
def resolve_raw_root(root: str | Path) -> Path:
    """The ``raw_data`` folder for ``root`` = ``raw_data`` itself or its parent."""
    root = Path(root)
    if (root / "raw_data").is_dir():
        return root / "raw_data"
    if root.is_dir():
        return root
    raise DataError(f"{root}: KITTI raw root not found (expected a folder holding raw_data/)")


def drive_folder(date: str, drive: int | str) -> str:
    """``<date>_drive_<NNNN>_sync`` from 1, ``"0001"``, ``"drive_0001"`` or the folder name."""
    if isinstance(drive, str) and drive.endswith("_sync"):
        return drive
    text = str(drive)
    m = re.fullmatch(r"(?:.*drive_)?(\d+)", text)
    if m is None:
        raise DataError(f"drive {drive!r}: expected a number or '<date>_drive_<NNNN>_sync'")
    return f"{date}_drive_{int(m.group(1)):04d}_sync"


def read_velodyne(path: str | Path) -> np.ndarray:
    """A KITTI velodyne scan: float32 (N, 4) x, y, z, reflectance (little-endian)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: velodyne scan not found (expected float32 x, y, z, r .bin)")
    size = path.stat().st_size
    if size % 16:
        raise DataError(
            f"{path}: velodyne scan of {size} bytes is not a multiple of 16 "
            "(expected float32 x, y, z, reflectance records)"
        )
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    bad = np.flatnonzero(~np.isfinite(pts[:, :3]).all(axis=1))
    if len(bad):
        raise DataError(
            f"{path}: non-finite coordinates in the scan ({len(bad)} of {len(pts)} points, "
            f"the first is point {int(bad[0])})"
        )
    return pts.astype(np.float32, copy=False)


def read_image_rgb(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image not found (expected an RGB PNG)")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: cannot decode the image (expected an RGB PNG)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from a PNG header without decoding; DataError when it is not a PNG."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as err:
        raise DataError(f"{path}: cannot read the image ({err})") from err
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DataError(f"{path}: not a PNG image (bad header)")
    w, h = struct.unpack(">II", head[16:24])
    if w == 0 or h == 0:
        raise DataError(f"{path}: PNG header gives an empty image ({w} x {h})")
    return int(w), int(h)


def check_oxts_packet(values: np.ndarray, path: str | Path) -> np.ndarray:
    """Reject packets whose pose fields cannot be a real pose (NaN, lat/lon out of range)."""
    pose = values[:6]
    if not np.all(np.isfinite(pose)):
        raise DataError(f"{path}: non-finite lat/lon/alt/roll/pitch/yaw {pose.tolist()}")
    if abs(pose[0]) > 90.0 or abs(pose[1]) > 180.0:
        raise DataError(f"{path}: lat/lon {pose[:2].tolist()} out of range (expected degrees)")
    if np.any(np.abs(pose[3:6]) > 2 * math.pi + 1e-6):
        raise DataError(f"{path}: roll/pitch/yaw {pose[3:6].tolist()} are not radians")
    return values


# --------------------------------------------------------------------------- one raw drive
class KittiRawDrive:
    """One KITTI raw drive folder: frames, images, scans, OXTS packets, timestamps, calibration.

    Frames are the ``image_02/data/*.png`` files in name order; ``i`` below is the index in
    that list (``frames[i]`` is the 10-digit name). The OXTS folder is optional (the real
    drive 0000 of the shared data has none): ``oxts(i)`` raises when it is missing.
    """

    def __init__(self, root: str | Path, date: str, drive: int | str) -> None:
        self.raw_root = resolve_raw_root(root)
        self.date = str(date)
        self.date_dir = self.raw_root / self.date
        if not self.date_dir.is_dir():
            raise DataError(
                f"{self.date_dir}: KITTI raw date folder not found "
                f"(expected raw_data/<date>/ with calib_*.txt and drive folders)"
            )
        self.name = drive_folder(self.date, drive)
        self.path = self.date_dir / self.name
        if not self.path.is_dir():
            raise DataError(f"{self.path}: KITTI raw drive folder not found")
        self.frames: list[str] = self._list_frames()
        self._index = {name: i for i, name in enumerate(self.frames)}

    def _list_frames(self) -> list[str]:
        """Frame names from image_02/data (else velodyne_points/data, else oxts/data)."""
        image_dir = self.path / "image_02" / "data"
        for folder, pattern in (
            (image_dir, "*.png"),
            (self.path / "velodyne_points" / "data", "*.bin"),
            (self.path / "oxts" / "data", "*.txt"),
        ):
            if folder.is_dir():
                frames = sorted(p.stem for p in folder.glob(pattern))
                if not frames:
                    raise DataError(f"{folder}: no frames (expected {pattern} files)")
                return frames
        raise DataError(
            f"{image_dir}: image_02 data folder not found (expected <frame>.png files; no "
            "velodyne_points/data or oxts/data either)"
        )

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"KittiRawDrive({self.path}, {len(self)} frames)"

    # ----------------------------------------------------------------- paths
    def frame_index(self, frame: int | str) -> int:
        """Index of a frame given by index or name (``"0000000012"`` or ``"0000000012.png"``)."""
        if isinstance(frame, (int, np.integer)):
            i = int(frame)
            if not 0 <= i < len(self.frames):
                raise DataError(f"{self.path}: frame index {i} out of range 0..{len(self) - 1}")
            return i
        name = Path(str(frame)).stem
        if name not in self._index:
            raise DataError(
                f"{self.path / 'image_02' / 'data' / (name + '.png')}: frame not in the drive"
            )
        return self._index[name]

    def _name(self, frame: int | str) -> str:
        return self.frames[self.frame_index(frame)]

    def image_path(self, frame: int | str) -> Path:
        return self.path / "image_02" / "data" / f"{self._name(frame)}.png"

    def velodyne_path(self, frame: int | str) -> Path:
        return self.path / "velodyne_points" / "data" / f"{self._name(frame)}.bin"

    def oxts_path(self, frame: int | str) -> Path:
        return self.path / "oxts" / "data" / f"{self._name(frame)}.txt"

    @property
    def has_oxts(self) -> bool:
        return (self.path / "oxts" / "data").is_dir()

    @property
    def has_velodyne(self) -> bool:
        return (self.path / "velodyne_points" / "data").is_dir()

    # ----------------------------------------------------------------- data
    @cached_property
    def calib(self) -> KittiCalib:
        """The day's calibration (``raw_data/<date>/calib_*.txt``)."""
        return read_kitti_calib(self.date_dir)

    def image(self, frame: int | str) -> np.ndarray:
        """The rectified image_02 frame, RGB uint8 (H, W, 3)."""
        return read_image_rgb(self.image_path(frame))

    def velodyne(self, frame: int | str) -> np.ndarray:
        """The velodyne scan, float32 (N, 4): x, y, z (m, velo frame), reflectance."""
        if not self.has_velodyne:
            raise DataError(
                f"{self.path / 'velodyne_points' / 'data'}: velodyne folder not found "
                "(expected <frame>.bin scans)"
            )
        return read_velodyne(self.velodyne_path(frame))

    def oxts(self, frame: int | str) -> np.ndarray:
        """The OXTS packet of a frame: 30 float64 fields (``dataformat.txt``)."""
        if not self.has_oxts:
            raise DataError(
                f"{self.path / 'oxts' / 'data'}: OXTS folder not found (expected <frame>.txt "
                "packets of 30 numbers)"
            )
        path = self.oxts_path(frame)
        return check_oxts_packet(read_oxts_packet(path), path)

    def oxts_all(self) -> np.ndarray:
        """(N, 30) packets of every frame (DataError naming the first broken one)."""
        return np.stack([self.oxts(i) for i in range(len(self))])

    def poses(self, frame: LocalFrame | None = None) -> np.ndarray:
        """(N, 4, 4) ``T_imu2enu`` of every frame (default frame: the first packet's)."""
        return oxts_to_poses(self.oxts_all(), frame)

    def timestamps(self, sensor: str = "image_02") -> np.ndarray:
        """POSIX seconds of every frame: ``sensor`` in image_02, velodyne, oxts."""
        if sensor not in SENSORS:
            raise ValueError(f"sensor {sensor!r}: expected one of {sorted(SENSORS)}")
        path = self.path / SENSORS[sensor] / "timestamps.txt"
        stamps = read_timestamps(path)
        if len(stamps) < len(self.frames):
            raise DataError(
                f"{path}: {len(stamps)} timestamps for {len(self.frames)} frames "
                "(expected one line per frame)"
            )
        return stamps

    def has_timestamps(self, sensor: str) -> bool:
        return (self.path / SENSORS[sensor] / "timestamps.txt").is_file()


# --------------------------------------------------------------------------- sequences
@dataclass
class SequenceFrame:
    """One frame of a drive in time order (KISS-ICP and the sequential localizer's input)."""

    index: int  # frame index in the drive (its image_02 file order)
    name: str  # 10-digit frame name
    timestamp: float  # s, POSIX time of the scan (velodyne timestamps, else OXTS, else image)
    points: np.ndarray  # (N, 4) float32 full scan: x, y, z (velo frame), reflectance
    time_frac: np.ndarray  # (N,) float64 in [0, 1]: per-point time within the sweep
    oxts: np.ndarray | None  # (30,) float64 OXTS packet (None when the drive has none)
    T_imu2enu: np.ndarray | None  # (4, 4) float64 in the sequence's LocalFrame
    image_loader: Callable[[], np.ndarray] = field(repr=False)

    @property
    def image(self) -> np.ndarray:
        """The image_02 frame, RGB uint8 (decoded on access)."""
        return self.image_loader()


class KittiSequence:
    """The frames of one drive in time order with full scans, per-point times and OXTS poses.

    ``frame`` is the local ENU frame of ``T_imu2enu`` (default: the devkit's, from the first
    readable OXTS packet of the drive). Iterating yields :class:`SequenceFrame` objects; a frame
    whose scan, OXTS packet or image header is broken is skipped with a logging warning and
    recorded in ``skipped`` as ``(index, reason)``. ``verify_images``: ``"header"`` checks the
    PNG signature (cheap), ``"decode"`` decodes every image, ``"none"`` only checks existence.
    """

    def __init__(
        self,
        root: str | Path,
        date: str,
        drive: int | str,
        *,
        start: int = 0,
        stop: int | None = None,
        step: int = 1,
        frame: LocalFrame | None = None,
        require_oxts: bool = True,
        verify_images: str = "header",
    ) -> None:
        if verify_images not in ("header", "decode", "none"):
            raise ValueError(f"verify_images={verify_images!r}: expected header, decode or none")
        self.drive = KittiRawDrive(root, date, drive)
        if require_oxts and not self.drive.has_oxts:
            raise DataError(
                f"{self.drive.path / 'oxts' / 'data'}: OXTS folder not found (a sequence needs "
                "the poses; pass require_oxts=False for scans only)"
            )
        self.indices = list(range(len(self.drive)))[start:stop:step]
        self.verify_images = verify_images
        self._frame = frame
        self.skipped: list[tuple[int, str]] = []
        self.timestamps = self._read_timestamps()
        order = np.argsort(self.timestamps[self.indices], kind="stable")
        self.indices = [self.indices[k] for k in order]

    def _read_timestamps(self) -> np.ndarray:
        for sensor in ("velodyne", "oxts", "image_02"):
            if self.drive.has_timestamps(sensor):
                return self.drive.timestamps(sensor)
        raise DataError(
            f"{self.drive.path}: no timestamps.txt under velodyne_points/, oxts/ or image_02/ "
            "(expected one 'YYYY-MM-DD HH:MM:SS.fffffffff' line per frame)"
        )

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def frame(self) -> LocalFrame | None:
        """The LocalFrame of the poses (the first readable packet's, unless one was given)."""
        if self._frame is None and self.drive.has_oxts:
            for i in self.indices:
                try:
                    self._frame = LocalFrame.from_oxts(self.drive.oxts(i))
                    break
                except DataError:
                    continue
        return self._frame

    def _skip(self, index: int, reason: str) -> None:
        log.warning("skipping frame %d of %s: %s", index, self.drive.name, reason)
        self.skipped.append((index, reason))

    def load(self, index: int) -> SequenceFrame:
        """Read one frame (raises DataError when broken)."""
        from sibcl_fg.odometry.kiss import kitti_time_frac

        drive = self.drive
        image_path = drive.image_path(index)
        if self.verify_images == "decode":
            img = drive.image(index)

            def loader(img: np.ndarray = img) -> np.ndarray:
                return img
        else:
            if self.verify_images == "header":
                png_size(image_path)
            elif not image_path.is_file():
                raise DataError(f"{image_path}: image not found")

            def loader(path: Path = image_path) -> np.ndarray:
                return read_image_rgb(path)

        points = drive.velodyne(index)  # refuses non-finite points
        oxts = T = None
        if drive.has_oxts:
            oxts = drive.oxts(index)
            frame = self.frame
            assert frame is not None
            T = oxts_to_poses(oxts, frame)
        time_frac = np.clip(kitti_time_frac(points[:, :3].astype(np.float64)), 0.0, 1.0)
        return SequenceFrame(
            index=index,
            name=drive.frames[index],
            timestamp=float(self.timestamps[index]),
            points=points,
            time_frac=time_frac,
            oxts=oxts,
            T_imu2enu=T,
            image_loader=loader,
        )

    def __iter__(self) -> Iterator[SequenceFrame]:
        self.skipped = []
        for index in self.indices:
            try:
                item = self.load(index)
            except DataError as err:
                self._skip(index, str(err))
                continue
            yield item


__all__ = [
    "N_OXTS_FIELDS",
    "SENSORS",
    "KittiRawDrive",
    "KittiSequence",
    "SequenceFrame",
    "check_oxts_packet",
    "drive_folder",
    "png_size",
    "read_image_rgb",
    "read_velodyne",
    "resolve_raw_root",
]
