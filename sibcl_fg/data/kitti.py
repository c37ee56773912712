"""KITTI raw drives, the KITTI-CVL dataset (three satellite layouts) and sequential access.

Layouts read (REFERENCE.md):

* KITTI raw: ``raw_data/<date>/<date>_drive_<NNNN>_sync/{image_02/data/*.png,
  velodyne_points/data/*.bin, oxts/data/*.txt}`` with ``timestamps.txt`` beside each ``data``
  folder and the day's calibration ``raw_data/<date>/calib_*.txt``. ``root`` may be
  ``raw_data`` itself or its parent.
* KITTI-CVL satellite imagery, one of (``KittiCVLConfig.layout``):

  - ``"patches"``: HighlyAccurate's ``satmap/<date>/<drive>/<frame>.png``, one 1280 x 1280
    patch per frame centred on its GPS position (zoom 18, scale 2), centre-cropped to
    ``sample.sat_size_px``;
  - ``"grid"``: SIBCL's ``satmap_18/satellite_<i>_lat_<lat>_long_<lon>_zoom_18_size_640x640_
    scale_2.png`` grid tiles, the frame paired with the nearest tile centre;
  - ``"tiles"``: an XYZ tile folder ``tiles/<z>/<x>/<y>.png``, stitched around the frame.

* Split files: a line per frame ``<date>/<drive>/<frame>.png``, test lines followed by three
  numbers in [-1, 1] (longitudinal shift x 20 m, lateral shift x 20 m, yaw x 10 deg).

Every missing or malformed input raises :class:`DataError` naming the file and what was
expected; sequential iteration (:class:`KittiSequence`) instead skips a broken frame with a
warning and records it in ``.skipped``.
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
from typing import Literal

import cv2
import numpy as np
from torch.utils.data import Dataset

from sibcl_fg.data.augment import Augmentation, AugmentConfig
from sibcl_fg.data.build import RawFrame, SampleConfig, build_sample
from sibcl_fg.data.calib import KittiCalib, read_kitti_calib
from sibcl_fg.data.oxts import N_OXTS_FIELDS, DataError, read_oxts_packet, read_timestamps
from sibcl_fg.data.sample import Sample
from sibcl_fg.data.sampling import frame_rng, sample_init_offset, split_offsets_to_init
from sibcl_fg.data.satmap import GridTileMap, PatchMap, SatCrop, SatelliteMap, XyzTileMap
from sibcl_fg.geometry.geodesy import LocalFrame, oxts_to_poses

log = logging.getLogger(__name__)

_DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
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


# --------------------------------------------------------------------------- KITTI-CVL
@dataclass
class KittiCVLConfig:
    """The KITTI-CVL dataset: KITTI raw + satellite imagery in one of three layouts."""

    root: Path = Path("data/KITTI")  # holds raw_data/ (or is it), split files, satellite
    split: str = "train"  # a split file path, or a name: <root>/<name>_files.txt, kitti_split/
    layout: Literal["patches", "grid", "tiles"] = "patches"
    sample: SampleConfig = field(default_factory=SampleConfig)
    use_split_offsets: bool = True  # priors from the numbers after a split line, when present
    offset_scale: tuple[float, float, float] = (20.0, 20.0, 10.0)  # m, m, deg (a, b, c)
    satmap_dir: str = "satmap"  # patches: <root>/<satmap_dir>/<date>/<drive>/<frame>.png
    grid_dir: str = "satmap_18"  # grid: <root>/<grid_dir>/satellite_<i>_lat_..._scale_2.png
    tiles_dir: str = "tiles"  # tiles: <root>/<tiles_dir>/<z>/<x>/<y>.png
    raw_dir: str = "raw_data"  # <root>/<raw_dir>/<date>/<drive>/ (root itself if absent)
    zoom: int = 18
    scale: int = 2  # tile scale: 2 = 512 px XYZ tiles, 1280 px patches at 640 x 640
    cache_tiles: int = 64  # decoded tiles kept per worker (tiles and grid layouts)
    patch_centre: Literal["auto", "exact", "grid"] = "auto"  # see satmap.PatchMap
    augment: AugmentConfig | None = None  # training augmentations (None: none)
    vary_per_epoch: bool = False  # redraw priors (without split offsets) and points per epoch
    max_frames: int | None = None  # keep the first N frames of the split (quick runs)


@dataclass(frozen=True)
class SplitFrame:
    """One line of a split file."""

    key: str  # <date>/<drive>/<frame>.png as written
    date: str
    drive: str  # <date>_drive_<NNNN>_sync
    frame: str  # 10-digit frame name (no suffix)
    split_file: Path
    line: int  # 1-based line number in split_file
    offsets: tuple[float, float, float] | None  # the test line's (a, b, c) in [-1, 1]


def resolve_split(root: Path, split: str | Path, raw_root: Path | None = None) -> Path:
    """A split file given as a path or a name: ``<name>_files.txt`` under ``root``
    (HighlyAccurate), ``root/kitti_split/`` or ``raw_data/kitti_split/`` (SIBCL)."""
    text = str(split)
    cands = [Path(text), root / text, root / f"{text}_files.txt",
             root / "kitti_split" / f"{text}_files.txt"]  # fmt: skip
    if raw_root is not None:
        cands.append(raw_root / "kitti_split" / f"{text}_files.txt")
    for cand in cands:
        if cand.is_file():
            return cand
    tried = ", ".join(str(c) for c in dict.fromkeys(cands))
    raise DataError(f"split {text!r}: split file not found (tried {tried})")


def read_split_file(path: Path) -> list[SplitFrame]:
    """Parse ``<date>/<drive>/<frame>.png [a b c]`` lines (blank and ``#`` lines skipped)."""
    out = []
    expected = "expected '<date>/<drive>/<frame>.png' optionally followed by three numbers"
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file (a split list expected)") from None
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{no}"
        if len(parts) not in (1, 4):
            raise DataError(f"{where}: {expected}, got {raw!r}")
        key = parts[0]
        segs = key.split("/")
        if len(segs) != 3 or not segs[2].endswith(".png") or not _DATE_RE.match(segs[0]):
            raise DataError(f"{where}: {expected}, got {raw!r}")
        offsets = None
        if len(parts) == 4:
            try:
                a, b, c = (float(v) for v in parts[1:])
            except ValueError as err:
                raise DataError(f"{where}: {expected}, got {raw!r}") from err
            if not all(math.isfinite(v) for v in (a, b, c)):
                raise DataError(f"{where}: non-finite offsets in {raw!r}")
            if not all(-1.0 <= v <= 1.0 for v in (a, b, c)):
                raise DataError(f"{where}: offsets must lie in [-1, 1], got {raw!r}")
            offsets = (a, b, c)
        date, drive, name = segs[0], drive_folder(segs[0], segs[1]), Path(segs[2]).stem
        out.append(SplitFrame(key, date, drive, name, path, no, offsets))
    return out


class KittiCVLDataset(Dataset):
    """KITTI-CVL frames as :class:`Sample` objects (torch ``Dataset``).

    Every split line is checked at construction: its image, scan, OXTS packet (and for the
    ``patches`` layout its satellite patch) must be on disk, else :class:`DataError` names the
    split file line and the missing path. The satellite map of the layout and the days'
    calibrations are opened then too. Items read the frame, cut the satellite crop around its
    GPS position and call :func:`build_sample`; the prior comes from the split line's offsets
    (``use_split_offsets``) or is drawn per frame and ``sample.init.seed``.
    """

    config_class = KittiCVLConfig

    def __init__(self, cfg: KittiCVLConfig | None = None) -> None:
        self.cfg = cfg = cfg or KittiCVLConfig()
        self.root = Path(cfg.root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: KITTI-CVL root folder not found")
        raw = self.root / cfg.raw_dir
        self.raw_root = raw if raw.is_dir() else self.root
        self.split_file = resolve_split(self.root, cfg.split, self.raw_root)
        frames = read_split_file(self.split_file)
        if cfg.max_frames is not None:
            frames = frames[: max(int(cfg.max_frames), 0)]
        if not frames:
            raise DataError(f"{self.split_file}: no frames in the split file")
        self.frames: list[SplitFrame] = frames
        self.epoch = 0
        self._augment = Augmentation(cfg.augment) if cfg.augment is not None else None
        self._calibs: dict[str, KittiCalib] = {}
        self._stamps: dict[tuple[str, str], np.ndarray] = {}
        self._map: SatelliteMap | PatchMap | None = None
        self._check_frames()
        self._map = self._open_map()

    # ----------------------------------------------------------------- construction checks
    def frame_paths(self, f: SplitFrame) -> dict[str, Path]:
        d = self.raw_root / f.date / f.drive
        paths = {
            "image": d / "image_02" / "data" / f"{f.frame}.png",
            "velodyne": d / "velodyne_points" / "data" / f"{f.frame}.bin",
            "oxts": d / "oxts" / "data" / f"{f.frame}.txt",
        }
        if self.cfg.layout == "patches":
            paths["satmap"] = self.root / self.cfg.satmap_dir / f.date / f.drive / f"{f.frame}.png"
        return paths

    def _check_frames(self) -> None:
        known_dirs: dict[Path, bool] = {}
        for f in self.frames:
            for what, path in self.frame_paths(f).items():
                parent = path.parent
                if parent not in known_dirs:
                    known_dirs[parent] = parent.is_dir()
                if not known_dirs[parent] or not path.is_file():
                    raise DataError(
                        f"{f.split_file}:{f.line}: frame {f.key} is not on disk: {path} "
                        f"not found (expected its {what} file)"
                    )
            if f.date not in self._calibs:
                self._calibs[f.date] = read_kitti_calib(self.raw_root / f.date)
            self._timestamps(f)

    def _timestamps(self, f: SplitFrame) -> np.ndarray:
        k = (f.date, f.drive)
        if k not in self._stamps:
            path = self.raw_root / f.date / f.drive / "image_02" / "timestamps.txt"
            self._stamps[k] = read_timestamps(path)
        stamps = self._stamps[k]
        i = int(f.frame) if f.frame.isdigit() else -1
        if not 0 <= i < len(stamps):
            path = self.raw_root / f.date / f.drive / "image_02" / "timestamps.txt"
            raise DataError(
                f"{f.split_file}:{f.line}: frame {f.key} has no timestamp: {path} has "
                f"{len(stamps)} lines (expected one per frame, line {i + 1} for this frame)"
            )
        return stamps

    def _open_map(self) -> SatelliteMap | PatchMap:
        cfg = self.cfg
        if cfg.layout == "patches":
            return PatchMap(self.root / cfg.satmap_dir, cfg.zoom, cfg.scale,
                            centre=cfg.patch_centre)  # fmt: skip
        if cfg.layout == "grid":
            return GridTileMap(self.root / cfg.grid_dir, cfg.zoom, cfg.scale,
                               cache_tiles=cfg.cache_tiles)  # fmt: skip
        if cfg.layout == "tiles":
            return XyzTileMap(self.root / cfg.tiles_dir, cfg.zoom, cfg.scale, cfg.cache_tiles)
        raise DataError(f"layout {cfg.layout!r}: expected patches, grid or tiles")

    # ----------------------------------------------------------------- items
    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the augmentation seeds (and of the redraws with ``vary_per_epoch``)."""
        self.epoch = int(epoch)

    def calib(self, date: str) -> KittiCalib:
        return self._calibs[date]

    def satellite_crop(
        self, f: SplitFrame, lat: float, lon: float, draw_key: str | None = None
    ) -> SatCrop:
        """The crop of ``sample.sat_size_px`` around the frame's GPS position, or, with
        ``sample.crop_jitter_m > 0``, around a point drawn uniformly in that box around it
        (east, north; per frame key ``draw_key`` and ``sample.init.seed``, stream 2)."""
        size = int(self.cfg.sample.sat_size_px)
        jitter = float(self.cfg.sample.crop_jitter_m)
        c_lat, c_lon = lat, lon
        if jitter > 0:
            rng = frame_rng(draw_key or f.key, self.cfg.sample.init.seed, stream=2)
            de, dn = rng.uniform(-jitter, jitter, 2)
            c_lat, c_lon, _ = LocalFrame(lat, lon).to_latlon(np.array([de, dn, 0.0]))
            c_lat, c_lon = float(c_lat), float(c_lon)
        m = self._map
        if isinstance(m, PatchMap):
            patch = m.patch(f.date, f.drive, f.frame, lat, lon)
            if jitter <= 0:
                return m.center_crop(patch, size)
            u, v = (float(x) for x in patch.latlon_to_uv(c_lat, c_lon))
            half = (size - 1) / 2.0
            return patch.sub_crop(math.floor(u - half + 0.5), math.floor(v - half + 0.5), size)
        assert m is not None
        return m.crop(c_lat, c_lon, size)

    def _in_depth_range(self, points: np.ndarray, calib: KittiCalib) -> np.ndarray:
        """The scan points whose camera depth can pass ``build_sample``'s depth test.

        ``build_sample`` keeps ``min_depth_m <= z_cam <= max_depth_m``; dropping the others
        here (with 1 mm of slack for float32 rounding) halves its work on a 360 deg scan
        without changing which points are valid.
        """
        T = calib.T_velo2cam2
        z = points[:, :3] @ T[2, :3].astype(np.float32) + np.float32(T[2, 3])
        cfg = self.cfg.sample
        keep = (z >= cfg.min_depth_m - 1e-3) & (z <= cfg.max_depth_m + 1e-3)
        return points[keep]

    def init_offset(self, f: SplitFrame, key: str) -> tuple[float, float, float]:
        """``(d_lat_m, d_lon_m, d_yaw_rad)`` of the prior of a frame."""
        if self.cfg.use_split_offsets and f.offsets is not None:
            return split_offsets_to_init(f.offsets, self.cfg.offset_scale)
        return sample_init_offset(key, self.cfg.sample.init)

    def __getitem__(self, index: int) -> Sample:
        f = self.frames[index]
        paths = self.frame_paths(f)
        image = read_image_rgb(paths["image"])
        points = read_velodyne(paths["velodyne"])
        oxts = check_oxts_packet(read_oxts_packet(paths["oxts"]), paths["oxts"])
        lat, lon, _, roll, pitch, yaw = (float(v) for v in oxts[:6])
        calib = self._calibs[f.date]
        points = self._in_depth_range(points, calib)
        draw_key = f.key
        rng = None
        if self.cfg.vary_per_epoch and self.epoch:
            draw_key = f"{f.key}#epoch{self.epoch}"
            rng = frame_rng(draw_key, self.cfg.sample.init.seed, stream=1)
        sat = self.satellite_crop(f, lat, lon, draw_key)
        ids = {
            "dataset": "kitti",
            "key": f.key,
            "date": f.date,
            "drive": f.drive,
            "frame": f.frame,
            "split": self.split_file.name,
            "split_line": f.line,
            "layout": self.cfg.layout,
        }
        frame = RawFrame(
            image_rgb=image,
            K=calib.K,
            points_velo=points,
            T_velo2cam=calib.T_velo2cam2,
            T_cam2imu=calib.T_cam2imu,
            lat=lat,
            lon=lon,
            roll=roll,
            pitch=pitch,
            yaw=yaw,
            sat=sat,
            timestamp=float(self._timestamps(f)[int(f.frame)]),
            ids=ids,
        )
        sample = build_sample(
            frame, self.cfg.sample, init_offset=self.init_offset(f, draw_key), rng=rng
        )
        if self._augment is not None:
            sample = self._augment(sample, self._augment.seed_for(f.key, self.epoch))
        return sample


__all__ = [
    "N_OXTS_FIELDS",
    "KittiCVLConfig",
    "KittiCVLDataset",
    "KittiRawDrive",
    "KittiSequence",
    "SequenceFrame",
    "SplitFrame",
    "read_split_file",
    "resolve_split",
    "drive_folder",
    "png_size",
    "read_image_rgb",
    "read_velodyne",
    "resolve_raw_root",
]
