"""Small writers and conventions of the layouts a synthetic world is written in: PNG bytes,
KITTI dates and timestamps, satmap windows around a GPS point, the height encoding of the
truth tiles, JSON-ready configs, and the XYZ satellite and truth tiles of a mosaic.

The conventions are documented in :mod:`sibcl_fg.synth.export` (and in ``world.json``).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sibcl_fg.config import to_dict
from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.geometry.geodesy import latlon_to_pixel
from sibcl_fg.io import atomic_write_bytes
from sibcl_fg.synth.satellite_sim import SatMosaic
from sibcl_fg.synth.world import TOWN_STYLES

SATMAP_SIZE_PX = 1280
DAY_START_S = 10 * 3600  # the world clock's t = 0 is 10:00:00 on the town's date
SATMAP_CONVENTION = (
    "top-left global pixel = (floor(px - 640 + 0.5), floor(py - 640 + 0.5)) with (px, py) = "
    "latlon_to_pixel(lat, lon, zoom, scale) of the frame's OXTS packet (pixel i covers "
    "[i, i+1)); with pixel (0,0) centre at uv (0,0) the GPS point is at "
    "uv = (px - 0.5 - gx0, py - 0.5 - gy0), within 0.5 px of c = 639.5 = (1280 - 1) / 2"
)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB (H, W, 3) uint8 image or a single-channel uint8/uint16 image."""
    img = np.ascontiguousarray(image)
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def town_date(style: str, seed: int) -> str:
    """The KITTI date folder of a town: ``2030_01_<DD>``, DD = 1 + (seed + 7 * style) % 28."""
    k = TOWN_STYLES.index(style) if style in TOWN_STYLES else 0
    return f"2030_01_{1 + (int(seed) + 7 * k) % 28:02d}"


def kitti_timestamp(date: str, t_s: float) -> str:
    """``2030-01-11 10:00:12.300000000`` for world-clock time ``t_s`` (s) on ``date``."""
    y, m, d = (int(v) for v in date.split("_"))
    total_ns = DAY_START_S * 10**9 + int(round(float(t_s) * 1e9))
    sec, ns = divmod(total_ns, 10**9)
    stamp = _dt.datetime(y, m, d) + _dt.timedelta(seconds=sec)
    return f"{stamp:%Y-%m-%d %H:%M:%S}.{ns:09d}"


def satmap_origin(
    lat: float, lon: float, zoom: int, scale: int, size: int = SATMAP_SIZE_PX
) -> tuple[int, int]:
    """Global pixel ``(gx0, gy0)`` of the top-left pixel of a satmap centred on lat/lon."""
    px, py = latlon_to_pixel(lat, lon, zoom, scale)
    h = size / 2
    return int(math.floor(float(px) - h + 0.5)), int(math.floor(float(py) - h + 0.5))


def satmap_gps_uv(
    lat: float, lon: float, zoom: int, scale: int, size: int = SATMAP_SIZE_PX
) -> tuple[float, float]:
    """Where the GPS point lies in its satmap, uv with pixel (0, 0) centre at (0, 0)."""
    gx0, gy0 = satmap_origin(lat, lon, zoom, scale, size)
    px, py = latlon_to_pixel(lat, lon, zoom, scale)
    return float(px) - 0.5 - gx0, float(py) - 0.5 - gy0


def fmt_pose(T: np.ndarray) -> str:
    """A KITTI odometry pose line: the 12 numbers of the row-major 3x4 of ``T``."""
    return " ".join(f"{v + 0.0:.9e}" for v in np.asarray(T, np.float64)[:3, :4].ravel())


def jsonable(x: Any) -> Any:
    """``x`` with numpy arrays and scalars as plain lists and numbers (dict keys as str)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


def config_dict(cfg: Any) -> Any:
    """A dataclass config as plain JSON data (numpy arrays as lists)."""
    return jsonable(to_dict(cfg))


def calib_dict(calib: KittiCalib) -> dict[str, Any]:
    """The calibration as plain JSON data."""
    return jsonable(
        {
            "P_rect_02": calib.P_rect_02,
            "R_rect_00": calib.R_rect_00,
            "image_size": list(calib.image_size),
            "R_velo2cam0": calib.R_velo2cam0,
            "t_velo2cam0": calib.t_velo2cam0,
            "R_imu2velo": calib.R_imu2velo,
            "t_imu2velo": calib.t_imu2velo,
        }
    )


def truth_alt0(sats: Sequence[SatMosaic]) -> float:
    """Integer-metre altitude 1 m below the lowest top surface of the mosaics."""
    lows = [float(np.nanmin(s.alt_m)) for s in sats if np.isfinite(s.alt_m).any()]
    return float(math.floor(min(lows)) - 1.0) if lows else 0.0


def encode_height_cm(alt_m: np.ndarray, alt0_m: float) -> np.ndarray:
    """uint16 centimetres above ``alt0_m``; 0 where ``alt_m`` is NaN (no surface)."""
    v = np.round((np.asarray(alt_m, np.float64) - alt0_m) * 100.0)
    v = np.where(np.isfinite(v), np.clip(v, 1, 65535), 0)
    return v.astype(np.uint16)


def decode_height_cm(value: np.ndarray, alt0_m: float) -> np.ndarray:
    """Inverse of :func:`encode_height_cm` (NaN where the value is 0)."""
    v = np.asarray(value, np.float64)
    return np.where(v > 0, alt0_m + v / 100.0, np.nan)


def write_tiles(out_root: Path, sat: SatMosaic, alt0_m: float) -> list[list[int]]:
    """Satellite and truth XYZ tiles of a mosaic; returns ``[[z, x, y], ...]``."""
    z = sat.zoom
    out = []
    for x, y in sat.tiles():
        img, cls, alt = sat.tile(x, y)
        base = Path(out_root)
        atomic_write_bytes(base / "tiles" / str(z) / str(x) / f"{y}.png", png_bytes(img))
        atomic_write_bytes(base / "truth" / str(z) / str(x) / f"{y}_class.png", png_bytes(cls))
        atomic_write_bytes(
            base / "truth" / str(z) / str(x) / f"{y}_height.png",
            png_bytes(encode_height_cm(alt, alt0_m)),
        )
        out.append([int(z), int(x), int(y)])
    return out
