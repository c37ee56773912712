"""The KITTI-CVL dataset (three satellite layouts) on KITTI raw drives.

Layouts read (REFERENCE.md):

* KITTI raw (read by :mod:`sibcl_fg.data.kitti_raw`, whose public names are importable from
  here too): ``raw_data/<date>/<date>_drive_<NNNN>_sync/{image_02/data/*.png,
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

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from torch.utils.data import Dataset

from sibcl_fg.data.augment import Augmentation, AugmentConfig
from sibcl_fg.data.build import RawFrame, SampleConfig, build_sample
from sibcl_fg.data.calib import KittiCalib, read_kitti_calib
from sibcl_fg.data.kitti_raw import (
    KittiRawDrive,
    KittiSequence,
    SequenceFrame,
    check_oxts_packet,
    drive_folder,
    png_size,
    read_image_rgb,
    read_velodyne,
    resolve_raw_root,
)
from sibcl_fg.data.oxts import N_OXTS_FIELDS, DataError, read_oxts_packet, read_timestamps
from sibcl_fg.data.sample import Sample
from sibcl_fg.data.sampling import frame_rng, sample_init_offset, split_offsets_to_init
from sibcl_fg.data.satmap import GridTileMap, PatchMap, SatCrop, SatelliteMap, XyzTileMap
from sibcl_fg.geometry.geodesy import LocalFrame

_DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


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

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        for i, v in enumerate(self.offset_scale):
            check_range(f"offset_scale[{i}]", v, ge=0)
        check_range("zoom", self.zoom, ge=0, le=23)
        check_range("scale", self.scale, ge=1, le=4)
        check_range("cache_tiles", self.cache_tiles, ge=1)
        check_range("max_frames", self.max_frames, ge=1, none_ok=True)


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
