"""FordAV-CVL: Ford Multi-AV Seasonal logs in the layout SIBCL's public Ford loader reads.

SIBCL (ICRA 2023) uses the logs ``2017-08-04-V2-Log4`` (train), ``2017-07-24-V2-Log4`` (val)
and ``2017-10-26-V2-Log4`` (test), the front-left camera (1656 x 860), 3D points from Ford's
prior 3D map and Google static-map satellite images at zoom 18, scale 2 (~0.22 m/px at 42.3 N).
Layout under ``root`` (the one ``pixloc/pixlib/datasets/ford.py`` reads, as its download
scripts unpack it)::

    V2/cameraFrontLeftIntrinsics.yaml       K (9 numbers); optional width / height
    V2/cameraFrontLeft_body.yaml            transform.translation {x,y,z}, .rotation {x,y,z,w}
    <log>/<log>-FL/<name>.png               front-left images
    <log>/pcd/<name without .png>.pcd       the frame's map points, camera frame (PCD)
    <log>/info_files/<log>-FL-names.txt     a header line, then one image name a line
    <log>/info_files/groundview_gps.npy     (N, >= 2): lat, lon (deg) [, alt] of the body
    <log>/info_files/groundview_{yaws,pitchs,rolls}_pose_gt.npy   (N,) deg, NED attitude
    <log>/info_files/groundview_satellite_pair.npy                (N,) satellite index
    <log>/Satellite_Images_18/satellite_<k>_lat_<lat>_long_<lon>_zoom_18_size_640x640_scale_2.png

Conventions (``sibcl_fg.synth.ford_layout`` writes a fixture in exactly these):

* Body frame x forward, y right, z down; its attitude is ``R_body2ned = Rz(heading)
  Ry(pitch) Rx(roll)`` (NED: x north, y east, z down; heading clockwise from north). SIBCL
  composes ``Pose.from_aa([roll, pitch, heading])``, an axis-angle vector that equals the ZYX
  Euler rotation only to first order in roll and pitch; here the Euler angles are used
  exactly. A :class:`Sample` wants the OXTS convention (x forward, y left, z up in ENU, yaw
  counter-clockwise from east): ``roll = roll_ned``, ``pitch = -pitch_ned``,
  ``yaw = 90 deg - heading``, and ``T_cam2imu = diag(1, -1, -1, 1) @ T_cam2body``.
* ``T_cam2body`` (the yaml) maps camera optical coordinates (x right, y down, z forward) to
  the body: ``p_body = R(q) p_cam + t`` with ``q = (w, x, y, z)`` as SIBCL reads it.
* Map points are read as camera-frame coordinates (SIBCL's ``points_type = 0``), so they reach
  :func:`build_sample` with ``T_velo2cam = I``. PCD ``ascii``, ``binary`` and
  ``binary_compressed`` files with float ``x y z`` fields are read (Open3D writes them).
* Intrinsics: ``K`` is for ``width`` x ``height`` of the yaml when it has them, else for
  Ford's 1656 x 860; it is scaled to the size of the image on disk (pixel-centre convention).
* Satellite georeference: the named lat/lon is the image centre ``uv = (1280 - 1) / 2`` on the
  Web Mercator raster (static-map ``center=``), read with :class:`GridTileMap`; the frame's
  image is the one ``groundview_satellite_pair`` names (SIBCL's pairing). The sample's crop
  (``sample.sat_size_px``) is centred on the frame's GPS (``sat_center="gps"``) or on the
  image centre (``"tile"``, SIBCL's input when ``sat_size_px = 1280``), cut from that image.
* Timestamps: image names are ``<microseconds since the epoch>.png``.

Every missing or malformed input raises :class:`DataError` naming the file and what was
expected; a crop leaving the paired image raises :class:`SatelliteCoverageError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np
from torch.utils.data import Dataset

from sibcl_fg.data.augment import Augmentation, AugmentConfig
from sibcl_fg.data.build import RawFrame, SampleConfig, build_sample
from sibcl_fg.data.ford_files import (
    CALIB_DIR,
    FORD_IMAGE_SIZE,
    FORD_LOGS,
    INFO_ARRAYS,
    INFO_DIR,
    POINTS_DIR,
    SAT_DIR,
    FordCalib,
    name_timestamp,
    ned_to_oxts,
    quaternion_to_matrix,
    read_ford_calib,
    read_info_array,
    read_names,
)
from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.sample import Sample
from sibcl_fg.data.satmap import GridTile, GridTileMap, SatCrop, SatelliteCoverageError

# --------------------------------------------------------------------------- PCD files
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2",
              ("U", 4): "<u4", ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2",
              ("I", 4): "<i4", ("I", 8): "<i8"}  # fmt: skip


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress LZF (liblzf) ``data`` to exactly ``out_len`` bytes (PCD binary_compressed)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise ValueError("truncated literal run")
            out += data[i : i + run]
            i += run
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("truncated back reference")
                length += data[i]
                i += 1
            if i >= n:
                raise ValueError("truncated back reference")
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            if ref < 0:
                raise ValueError("back reference before the start")
            for k in range(length + 2):  # byte by byte: the source may overlap the output
                out.append(out[ref + k])
    if len(out) != out_len:
        raise ValueError(f"decompressed {len(out)} bytes, header says {out_len}")
    return bytes(out)


class _PcdLayout(NamedTuple):
    """What a PCD header says about the data."""

    names: list[str]
    dtypes: list[np.dtype]
    counts: list[int]
    n: int  # points
    kind: str  # ascii, binary or binary_compressed


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """The fields of a PCD v0.5-0.7 file (``ascii``, ``binary``, ``binary_compressed``) as
    ``{name: (N,) or (N, count) array}``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: point file not found (expected a PCD file of map points)")
    raw = path.read_bytes()
    header, pos = _pcd_header(path, raw)
    layout = _pcd_layout(path, header)
    body = raw[pos:]
    if layout.kind == "ascii":
        return _pcd_ascii(path, body, layout)
    if layout.kind == "binary":
        return _pcd_binary(path, body, layout)
    if layout.kind == "binary_compressed":
        return _pcd_compressed(path, body, layout)
    raise DataError(f"{path}: PCD DATA {layout.kind!r} not supported (expected ascii, binary or "
                    "binary_compressed)")  # fmt: skip


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The header lines up to DATA as ``{KEY: values}`` and the offset of the data."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataError(f"{path}: PCD header without a DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            return header, pos


def _pcd_layout(path: Path, header: dict[str, list[str]]) -> _PcdLayout:
    """Fields, their numpy types and counts, the number of points and the data kind."""
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = [v.upper() for v in header["TYPE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0]) if "POINTS" in header else (
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))  # fmt: skip
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise DataError(f"{path}: malformed PCD header ({err!r}); expected FIELDS, SIZE, TYPE, "
                        "COUNT, POINTS and DATA lines") from err  # fmt: skip
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise DataError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    try:
        dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes, strict=True)]
    except KeyError as err:
        raise DataError(f"{path}: unsupported PCD field type/size {err}") from err
    return _PcdLayout(names, dtypes, counts, n, kind)


def _pcd_ascii(path: Path, body: bytes, layout: _PcdLayout) -> dict[str, np.ndarray]:
    """Fields of ``DATA ascii``: whitespace-separated numbers, one point a line."""
    names, dtypes, counts, n = layout.names, layout.dtypes, layout.counts, layout.n
    fields: dict[str, np.ndarray] = {}
    text = body.decode("ascii", errors="replace").split()
    ncol = sum(counts)
    if len(text) < n * ncol:
        raise DataError(f"{path}: ascii PCD has {len(text)} values, expected {n} x {ncol}")
    try:
        table = np.array(text[: n * ncol], dtype=np.float64).reshape(n, ncol)
    except ValueError as err:
        raise DataError(f"{path}: ascii PCD data is not numeric") from err
    col = 0
    for name, dt, c in zip(names, dtypes, counts, strict=True):
        fields[name] = table[:, col : col + c].astype(dt).squeeze(-1) if c == 1 else \
            table[:, col : col + c].astype(dt)  # fmt: skip
        col += c
    return fields


def _pcd_binary(path: Path, body: bytes, layout: _PcdLayout) -> dict[str, np.ndarray]:
    """Fields of ``DATA binary``: packed point records."""
    names, dtypes, counts, n = layout.names, layout.dtypes, layout.counts, layout.n
    rec = np.dtype(
        [(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts, strict=True))]
    )
    if len(body) < n * rec.itemsize:
        raise DataError(f"{path}: binary PCD has {len(body)} data bytes, expected "
                        f"{n} points x {rec.itemsize} bytes")  # fmt: skip
    arr = np.frombuffer(body[: n * rec.itemsize], dtype=rec, count=n)
    return {
        name: arr[f"f{i}"][:, 0].copy() if c == 1 else arr[f"f{i}"].copy()
        for i, (name, c) in enumerate(zip(names, counts, strict=True))
    }


def _pcd_compressed(path: Path, body: bytes, layout: _PcdLayout) -> dict[str, np.ndarray]:
    """Fields of ``DATA binary_compressed``: two size words, then LZF of the fields stored
    column after column."""
    names, dtypes, counts, n = layout.names, layout.dtypes, layout.counts, layout.n
    if len(body) < 8:
        raise DataError(f"{path}: binary_compressed PCD without its size words")
    csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
    try:
        data = lzf_decompress(body[8 : 8 + csize], usize)
    except ValueError as err:
        raise DataError(f"{path}: corrupt LZF data in binary_compressed PCD ({err})") from err
    fields: dict[str, np.ndarray] = {}
    off = 0
    for name, dt, c in zip(names, dtypes, counts, strict=True):  # column-major fields
        nb = n * c * dt.itemsize
        if off + nb > len(data):
            raise DataError(f"{path}: binary_compressed PCD data too short for {n} points")
        a = np.frombuffer(data[off : off + nb], dtype=dt).reshape(n, c)
        fields[name] = a[:, 0].copy() if c == 1 else a.copy()
        off += nb
    return fields


def read_pcd_xyz(path: str | Path) -> np.ndarray:
    """(N, 3) float64 ``x y z`` of a PCD file (rows with a non-finite coordinate dropped)."""
    f = read_pcd(path)
    missing = [k for k in "xyz" if k not in f]
    if missing:
        raise DataError(f"{path}: PCD without field(s) {missing} (expected x, y, z)")
    xyz = np.stack([np.asarray(f[k], np.float64) for k in "xyz"], -1)
    return xyz[np.all(np.isfinite(xyz), axis=1)]


# --------------------------------------------------------------------------- the dataset
@dataclass
class FordCVLConfig:
    """A FordAV-CVL log as a dataset of :class:`Sample` s."""

    root: str = "data/FordAV"  # holds V2/ and the log folders
    split: Literal["train", "val", "test"] = "test"  # picks the log when `log` is empty
    log: str = ""  # a log id, e.g. 2017-10-26-V2-Log4 ("" -> FORD_LOGS[split])
    frame_start: int = 0  # frames [start:stop:step] of the log's name list
    frame_stop: int | None = None
    frame_step: int = 1
    sample: SampleConfig = field(default_factory=SampleConfig)
    sat_center: Literal["gps", "tile"] = "gps"  # crop centre: the frame's GPS or its image's
    sat_zoom: int = 18
    sat_scale: int = 2
    augment: AugmentConfig | None = None  # training augmentations (None: none)


class FordCVLDataset(Dataset):
    """FordAV-CVL frames of one log as :class:`Sample` s (see the module docstring).

    ``sample.points_cam`` are the frame's map points (``pcd``) in the front-left camera frame;
    ``pose_gt`` comes from ``groundview_gps`` and the NED attitude; ``pose_init`` is drawn by
    ``sample.init`` (paper: +-10 m, +-10 m, +-30 deg) from the frame key ``<log>/<name>``.
    """

    config_class = FordCVLConfig

    def __init__(self, cfg: FordCVLConfig | None = None) -> None:
        self.cfg = cfg = cfg or FordCVLConfig()
        self.root = Path(cfg.root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: Ford root folder not found (expected {CALIB_DIR}/ and "
                            "the log folders)")  # fmt: skip
        if not cfg.log and cfg.split not in FORD_LOGS:
            raise ValueError(
                f"FordCVLConfig.split must be one of {sorted(FORD_LOGS)} when no "
                f"log is given, got {cfg.split!r}"
            )
        self.log_id = cfg.log or FORD_LOGS[cfg.split]
        self.log_dir = self.root / self.log_id
        if not self.log_dir.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise DataError(f"{self.log_dir}: Ford log folder not found (expected "
                            f"<root>/{self.log_id}/ with {INFO_DIR}/, {self.log_id}-FL/, "
                            f"{POINTS_DIR}/, {SAT_DIR}/; folders present: {have})")  # fmt: skip
        self.calib = read_ford_calib(self.root / CALIB_DIR)
        info = self.log_dir / INFO_DIR
        self.names_file = info / f"{self.log_id}-FL-names.txt"
        self.all_names = read_names(self.names_file)
        n = len(self.all_names)
        self.gps = read_info_array(info / INFO_ARRAYS["gps"], n, 2, "GPS (lat, lon[, alt])")
        bad = np.flatnonzero((np.abs(self.gps[:, 0]) >= 90) | (np.abs(self.gps[:, 1]) > 180))
        if len(bad):
            raise DataError(f"{info / INFO_ARRAYS['gps']}: row {int(bad[0])} is not a lat/lon "
                            f"in degrees: {self.gps[bad[0]].tolist()}")  # fmt: skip
        self.heading_deg = read_info_array(info / INFO_ARRAYS["yaw"], n, None, "heading (deg)")
        self.pitch_deg = read_info_array(info / INFO_ARRAYS["pitch"], n, None, "pitch (deg)")
        self.roll_deg = read_info_array(info / INFO_ARRAYS["roll"], n, None, "roll (deg)")
        pair = read_info_array(info / INFO_ARRAYS["pair"], n, None, "satellite index")
        if np.any(pair != np.round(pair)) or np.any(pair < 0):
            raise DataError(f"{info / INFO_ARRAYS['pair']}: expected non-negative integer "
                            "satellite indices")  # fmt: skip
        self.pair = pair.astype(np.int64)
        sel = range(n)[cfg.frame_start : cfg.frame_stop : cfg.frame_step]
        self.frames = list(sel)
        if not self.frames:
            raise DataError(f"{self.names_file}: no frames in [{cfg.frame_start}:"
                            f"{cfg.frame_stop}:{cfg.frame_step}] of {n}")  # fmt: skip
        # satellite images: SIBCL's grid names, indexed by their <k>
        self.sat_dir = self.log_dir / SAT_DIR
        if not self.sat_dir.is_dir():
            raise DataError(f"{self.sat_dir}: satellite image folder not found (expected "
                            "satellite_<k>_lat_<lat>_long_<lon>_zoom_18_size_640x640_scale_2"
                            ".png files)")  # fmt: skip
        self.sat_map = GridTileMap(self.sat_dir, zoom=cfg.sat_zoom, scale=cfg.sat_scale)
        self.sat_tiles: dict[int, GridTile] = {}
        for t in self.sat_map.tiles:
            if t.index in self.sat_tiles:
                raise DataError(f"{t.path}: satellite index {t.index} also used by "
                                f"{self.sat_tiles[t.index].path}")  # fmt: skip
            self.sat_tiles[t.index] = t
        for i in self.frames:
            if int(self.pair[i]) not in self.sat_tiles:
                raise DataError(
                    f"{self.sat_dir}/satellite_{int(self.pair[i])}_lat_*_long_*.png: satellite "
                    f"image not found (frame {self.all_names[i]} is paired with index "
                    f"{int(self.pair[i])} in {info / INFO_ARRAYS['pair']})"
                )
        self._augment = Augmentation(cfg.augment) if cfg.augment is not None else None
        self.epoch = 0

    # ---- paths and raw access
    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"FordCVLDataset({self.log_dir}, {len(self)} frames)"

    @property
    def names(self) -> list[str]:
        """Image names of the selected frames, in order."""
        return [self.all_names[i] for i in self.frames]

    def image_path(self, i: int) -> Path:
        return self.log_dir / f"{self.log_id}-FL" / self.all_names[i]

    def points_path(self, i: int) -> Path:
        return self.log_dir / POINTS_DIR / (Path(self.all_names[i]).stem + ".pcd")

    def timestamp(self, i: int) -> float:
        """POSIX seconds of log frame ``i`` (its name is the time in microseconds)."""
        return name_timestamp(self.all_names[i])

    def frame_key(self, i: int) -> str:
        return f"{self.log_id}/{self.all_names[i]}"

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB front-left image of log frame ``i``."""
        path = self.image_path(i)
        if not path.is_file():
            raise DataError(f"{path}: front-left image not found (listed in {self.names_file})")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: not a readable image (expected a PNG/JPEG)")
        return np.ascontiguousarray(img[..., ::-1])

    def points(self, i: int) -> np.ndarray:
        """(M, 3) map points of log frame ``i`` in the camera frame (at least one)."""
        path = self.points_path(i)
        xyz = read_pcd_xyz(path)
        if len(xyz) == 0:
            raise DataError(f"{path}: no points (expected the frame's map points in the "
                            "front-left camera frame)")  # fmt: skip
        return xyz

    def attitude(self, i: int) -> tuple[float, float, float]:
        """OXTS-convention (roll, pitch, yaw) in rad of log frame ``i``."""
        r, p, y = ned_to_oxts(self.roll_deg[i], self.pitch_deg[i], self.heading_deg[i])
        return float(r), float(p), float(y)

    def sat_tile(self, i: int) -> GridTile:
        return self.sat_tiles[int(self.pair[i])]

    def satellite(self, i: int) -> SatCrop:
        """The ``sample.sat_size_px`` crop of log frame ``i`` from its paired image."""
        tile = self.sat_tile(i)
        s = int(self.cfg.sample.sat_size_px)
        lat, lon = (tile.lat, tile.lon) if self.cfg.sat_center == "tile" else \
            (float(self.gps[i, 0]), float(self.gps[i, 1]))  # fmt: skip
        try:
            return self.sat_map.crop_in_tile(tile, lat, lon, s)
        except SatelliteCoverageError as err:
            raise SatelliteCoverageError(f"frame {self.frame_key(i)}: {err}") from err

    # ---- samples
    def set_epoch(self, epoch: int) -> None:
        """Augmentation seeds change with the epoch (see ``registry.set_epoch``)."""
        self.epoch = int(epoch)

    def load(self, i: int) -> Sample:
        """The sample of log frame ``i`` (an index into the names file, not into ``frames``)."""
        img = self.image(i)
        h, w = img.shape[:2]
        xyz = self.points(i)
        pts = np.concatenate([xyz, np.zeros((len(xyz), 1))], 1).astype(np.float32)
        roll, pitch, yaw = self.attitude(i)
        tile = self.sat_tile(i)
        ids = {
            "dataset": "ford",
            "key": self.frame_key(i),
            "log": self.log_id,
            "frame": Path(self.all_names[i]).stem,
            "index": int(i),
            "satellite": tile.path.name,
        }
        frame = RawFrame(
            image_rgb=img,
            K=self.calib.K_for(w, h),
            points_velo=pts,
            T_velo2cam=np.eye(4),
            T_cam2imu=self.calib.T_cam2imu,
            lat=float(self.gps[i, 0]),
            lon=float(self.gps[i, 1]),
            roll=roll,
            pitch=pitch,
            yaw=yaw,
            sat=self.satellite(i),
            timestamp=self.timestamp(i),
            ids=ids,
        )
        sample = build_sample(frame, self.cfg.sample)
        if self._augment is not None:
            sample = self._augment(sample, self._augment.seed_for(ids["key"], self.epoch))
        return sample

    def __getitem__(self, idx: int) -> Sample:
        if not -len(self) <= idx < len(self):
            raise IndexError(f"index {idx} out of range for {len(self)} frames")
        return self.load(self.frames[idx])


__all__ = [
    "FORD_IMAGE_SIZE",
    "FORD_LOGS",
    "FordCVLConfig",
    "FordCVLDataset",
    "FordCalib",
    "lzf_decompress",
    "ned_to_oxts",
    "quaternion_to_matrix",
    "read_ford_calib",
    "read_info_array",
    "read_names",
    "read_pcd",
    "read_pcd_xyz",
]
