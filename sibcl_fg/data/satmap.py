"""Satellite maps: georeferenced, north-up crops from XYZ tiles, per-frame patches or SIBCL's grid.

Every map hands out a :class:`SatCrop`: an image on the map's Web Mercator pixel grid (zoom
``z``, tile scale ``s``) and its georeference. Conventions (``docs/CONVENTIONS.md``,
``geometry/satellite.py``):

* Pixel centres: the centre of pixel ``(0, 0)`` is at ``uv = (0, 0)``; an ``S`` px crop spans
  ``[-0.5, S - 0.5]``. Geodesy's continuous global pixels (:func:`latlon_to_pixel`) put the
  *corner* of pixel ``i`` at ``i``, so global pixel column ``gx`` has its centre at ``gx + 0.5``.
* Reference point: ``proj.c`` is the crop's reference pixel and ``center_latlon`` the exact
  lat/lon of ``uv = c``. For the crops cut here ``c = ((S - 1) / 2, (S - 1) / 2)``: the crop
  is the ``S x S`` window of the map's pixel grid whose centre is nearest to the requested
  point, so ``center_latlon`` is within half a pixel of it (a pixel corner for even ``S``, a
  pixel centre for odd ``S``).
* Inside a crop, ``uv`` and global pixels differ by a constant:
  ``g = g_ref + (uv - c)`` with ``g_ref = latlon_to_pixel(center_latlon)``. So a crop is
  exactly affine in the scaled-Mercator local frame of its reference point (``LocalFrame`` at
  ``center_latlon``, scale ``cos(lat_ref)``): ``u = c_u + x / gamma``, ``v = c_v - y / gamma``
  with ``gamma = meters_per_pixel(lat_ref, zoom, scale)`` (``SatCrop.local_frame``).

Layouts read here (``docs/REFERENCE.md``):

* :class:`XyzTileMap`: ``root/{z}/{x}/{y}.png`` slippy-map tiles of ``256 * scale`` px,
  stitched as needed, with an LRU cache of decoded tiles.
* :class:`PatchMap`: HighlyAccurate's KITTI-CVL patches ``satmap/<date>/<drive>/<frame>.png``,
  1280 px centred on the frame's GPS position (see the class for the centre pixel).
* :class:`GridTileMap`: SIBCL's ``satmap_18/satellite_<i>_lat_<lat>_long_<lon>_zoom_18_size_
  640x640_scale_2.png`` (1280 px centred at ``lat, lon``), a frame paired with the tile whose
  centre is nearest.

Every bad input raises :class:`~sibcl_fg.data.oxts.DataError` (a crop leaving the coverage:
its subclass :class:`SatelliteCoverageError`) naming the file or the point and what was
expected.
"""

from __future__ import annotations

import json
import math
import re
from abc import ABC, abstractmethod
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.geometry.geodesy import (
    TILE_SIZE,
    LocalFrame,
    latlon_to_pixel,
    meters_per_pixel,
    pixel_to_latlon,
)
from sibcl_fg.geometry.satellite import SatelliteProjection

PATCH_SIZE_PX = 1280
"""Side of a HighlyAccurate patch and of a SIBCL grid tile (640 x 640 at scale 2)."""


class SatelliteCoverageError(DataError):
    """A requested crop leaves the area the satellite map covers."""


# --------------------------------------------------------------------------- the crop
@dataclass
class SatCrop:
    """A north-up satellite crop and its georeference.

    ``image`` is ``(S, S, 3)`` uint8 RGB (``XyzTileMap(mode="raw")`` keeps the tiles' own
    single-channel dtype). ``proj``: size ``S``, ``gamma = meters_per_pixel(lat_ref, zoom,
    scale)`` and the reference pixel ``c`` (float64). ``center_latlon``: exact ``(lat, lon)``
    in degrees of ``uv = c``. ``source``: the file(s) the pixels came from.
    """

    image: np.ndarray
    proj: SatelliteProjection
    center_latlon: tuple[float, float]
    zoom: int
    scale: int
    source: str

    @property
    def size(self) -> int:
        """Side ``S`` in pixels."""
        return int(self.image.shape[1])

    @property
    def gamma(self) -> float:
        """Metres per pixel at the reference latitude."""
        return float(self.proj.gamma)

    @property
    def c(self) -> tuple[float, float]:
        """The reference pixel ``(c_u, c_v)``."""
        cu, cv = self.proj.c.tolist()
        return float(cu), float(cv)

    def global_ref_px(self) -> tuple[float, float]:
        """Continuous global pixels (geodesy convention) of the reference point."""
        gx, gy = latlon_to_pixel(*self.center_latlon, self.zoom, self.scale)
        return float(gx), float(gy)

    def latlon_to_uv(self, lat: Any, lon: Any) -> tuple[np.ndarray, np.ndarray]:
        """Crop pixels ``(u, v)`` (pixel-centre convention) of WGS84 points (exact Mercator)."""
        gx, gy = latlon_to_pixel(
            np.asarray(lat, np.float64), np.asarray(lon, np.float64), self.zoom, self.scale
        )
        rx, ry = self.global_ref_px()
        cu, cv = self.c
        return np.asarray(gx - rx + cu), np.asarray(gy - ry + cv)

    def uv_to_latlon(self, u: Any, v: Any) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`latlon_to_uv`."""
        rx, ry = self.global_ref_px()
        cu, cv = self.c
        gx = np.asarray(u, np.float64) - cu + rx
        gy = np.asarray(v, np.float64) - cv + ry
        lat, lon = pixel_to_latlon(gx, gy, self.zoom, self.scale)
        return np.asarray(lat), np.asarray(lon)

    def local_frame(self, alt0: float = 0.0) -> LocalFrame:
        """The crop's local ENU frame: scaled Mercator at ``center_latlon``, scale cos(lat)."""
        return LocalFrame(self.center_latlon[0], self.center_latlon[1], alt0)

    def sub_crop(self, x0: int, y0: int, size_px: int) -> SatCrop:
        """The ``size_px`` window with top-left pixel ``(x0, y0)``; its reference pixel is its
        own centre ``(size_px - 1) / 2`` and ``center_latlon`` is recomputed exactly."""
        x0, y0, s = int(x0), int(y0), int(size_px)
        h, w = self.image.shape[:2]
        if s < 1 or x0 < 0 or y0 < 0 or x0 + s > w or y0 + s > h:
            raise SatelliteCoverageError(
                f"{self.source}: a {s} px window at pixel ({x0}, {y0}) does not fit in the "
                f"{w} x {h} px crop"
            )
        img = self.image[y0 : y0 + s, x0 : x0 + s].copy()
        half = (s - 1) / 2.0
        lat, lon = self.uv_to_latlon(x0 + half, y0 + half)
        return _make_crop(img, (float(lat), float(lon)), self.zoom, self.scale, self.source)


def _make_crop(
    image: np.ndarray, latlon: tuple[float, float], zoom: int, scale: int, source: str
) -> SatCrop:
    s = int(image.shape[1])
    gamma = float(meters_per_pixel(latlon[0], zoom, scale))
    proj = SatelliteProjection.from_gamma(gamma, s)  # c = (s - 1) / 2, float64
    return SatCrop(image, proj, (float(latlon[0]), float(latlon[1])), int(zoom), int(scale), source)


def center_crop(crop: SatCrop, size_px: int) -> SatCrop:
    """The ``size_px`` sub-crop whose centre is nearest to ``crop``'s reference pixel.

    The georeference stays exact: the new ``center_latlon`` is the lat/lon of the new centre
    ``(size_px - 1) / 2`` (within half a pixel of the old reference point when the parities
    of the sizes differ, identical otherwise).
    """
    s = int(size_px)
    cu, cv = crop.c
    half = (s - 1) / 2.0
    x0 = int(math.floor(cu - half + 0.5))
    y0 = int(math.floor(cv - half + 0.5))
    return crop.sub_crop(x0, y0, s)


def _window_origin(u: float, v: float, size_px: int) -> tuple[int, int]:
    """Top-left pixel of the ``size_px`` window whose centre is nearest to ``uv``."""
    half = (size_px - 1) / 2.0
    return int(math.floor(u - half + 0.5)), int(math.floor(v - half + 0.5))


def _check_size(size_px: int) -> int:
    s = int(size_px)
    if s < 1 or s != size_px:
        raise ValueError(f"crop size must be a positive integer number of pixels, got {size_px}")
    return s


def _decode(path: Path, raw: bool = False) -> np.ndarray:
    """Decode an image file: RGB uint8 (H, W, 3), or as stored (``raw``)."""
    if not path.is_file():
        raise DataError(f"{path}: satellite image not found")
    flag = cv2.IMREAD_UNCHANGED if raw else cv2.IMREAD_COLOR
    img = cv2.imread(str(path), flag)
    if img is None:
        raise DataError(f"{path}: not a readable image (expected a PNG/JPEG satellite image)")
    if not raw:
        img = np.ascontiguousarray(img[..., ::-1])  # BGR -> RGB
    return img


class _LRU:
    """A small LRU cache of decoded images, with hit / decode counters."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(int(capacity), 0)
        self._items: OrderedDict[Any, np.ndarray] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: Any, load: Any) -> np.ndarray:
        if key in self._items:
            self._items.move_to_end(key)
            self.hits += 1
            return self._items[key]
        self.misses += 1
        value = load()
        if self.capacity:
            self._items[key] = value
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return value

    def info(self) -> dict[str, int]:
        return {
            "hits": self.hits,
            "decodes": self.misses,
            "size": len(self._items),
            "capacity": self.capacity,
        }

    def clear(self) -> None:
        self._items.clear()


def _fmt_latlon(lat: float, lon: float) -> str:
    return f"({lat:.7f}, {lon:.7f})"


# --------------------------------------------------------------------------- the interface
class SatelliteMap(ABC):
    """A satellite map that can cut a georeferenced crop around any covered point."""

    zoom: int
    scale: int

    @abstractmethod
    def crop(self, lat: float, lon: float, size_px: int) -> SatCrop:
        """The ``size_px`` crop on the map's pixel grid whose centre is nearest to ``(lat,
        lon)``; reference pixel ``c = (S - 1) / 2``, ``center_latlon`` its exact lat/lon.
        Raises :class:`SatelliteCoverageError` when the crop leaves the coverage."""

    @abstractmethod
    def covers(self, lat: float, lon: float, size_px: int) -> bool:
        """Whether :meth:`crop` of that point and size lies inside the coverage."""

    def coverage(self) -> str:
        """A one-line description of what the map covers (for error messages)."""
        return type(self).__name__


# --------------------------------------------------------------------------- XYZ tiles
class XyzTileMap(SatelliteMap):
    """Slippy-map tiles ``root/{z}/{x}/{y}<suffix>`` (``256 * scale`` px each), stitched.

    ``mode="rgb"`` decodes colour tiles to RGB uint8; ``mode="raw"`` keeps single-channel
    tiles as stored (e.g. the synthetic world's ``truth/{z}/{x}/{y}_class.png`` with
    ``suffix="_class.png"``). Decoded tiles are kept in an LRU cache of ``cache_tiles``
    entries (``cache_info()`` counts hits and decodes). A needed tile that is not on disk
    raises :class:`SatelliteCoverageError` naming its path and the tiles that exist.
    """

    def __init__(
        self,
        root: str | Path,
        zoom: int = 18,
        scale: int = 2,
        cache_tiles: int = 256,
        *,
        suffix: str = ".png",
        mode: Literal["rgb", "raw"] = "rgb",
    ) -> None:
        self.root = Path(root)
        self.zoom = int(zoom)
        self.scale = int(scale)
        self.tile_px = TILE_SIZE * self.scale
        self.suffix = suffix
        self.mode = mode
        if mode not in ("rgb", "raw"):
            raise ValueError(f"mode must be 'rgb' or 'raw', got {mode!r}")
        zdir = self.root / str(self.zoom)
        if not zdir.is_dir():
            have = (
                sorted(p.name for p in self.root.iterdir() if p.is_dir())
                if self.root.is_dir()
                else []
            )
            what = f"zoom folders present: {have}" if self.root.is_dir() else "folder not found"
            raise DataError(f"{zdir}: XYZ tile folder of zoom {self.zoom} not found ({what})")
        self._cache = _LRU(cache_tiles)
        self._index: set[tuple[int, int]] | None = None

    # ---- tiles
    def tile_path(self, x: int, y: int) -> Path:
        return self.root / str(self.zoom) / str(int(x)) / f"{int(y)}{self.suffix}"

    def tile_index(self) -> set[tuple[int, int]]:
        """``{(x, y)}`` of the tiles on disk (scanned once)."""
        if self._index is None:
            idx: set[tuple[int, int]] = set()
            zdir = self.root / str(self.zoom)
            for xdir in zdir.iterdir():
                if not (xdir.is_dir() and xdir.name.isdigit()):
                    continue
                for f in xdir.iterdir():
                    name = f.name
                    if name.endswith(self.suffix) and name[: -len(self.suffix)].isdigit():
                        idx.add((int(xdir.name), int(name[: -len(self.suffix)])))
            self._index = idx
        return self._index

    def has_tile(self, x: int, y: int) -> bool:
        if self._index is not None:
            return (int(x), int(y)) in self._index
        return self.tile_path(x, y).is_file()

    def tile(self, x: int, y: int) -> np.ndarray:
        """The decoded tile ``(x, y)`` (cached)."""
        return self._cache.get((int(x), int(y)), lambda: self._load_tile(int(x), int(y)))

    def _load_tile(self, x: int, y: int) -> np.ndarray:
        path = self.tile_path(x, y)
        if not path.is_file():
            raise SatelliteCoverageError(
                f"{path}: tile ({x}, {y}) at zoom {self.zoom} not found; {self.coverage()}"
            )
        img = _decode(path, raw=self.mode == "raw")
        t = self.tile_px
        if img.shape[:2] != (t, t):
            raise DataError(
                f"{path}: tile is {img.shape[1]} x {img.shape[0]} px, expected {t} x {t} "
                f"(256 * scale {self.scale})"
            )
        if self.mode == "raw" and img.ndim != 2:
            raise DataError(f"{path}: expected a single-channel tile in mode 'raw'")
        return img

    def cache_info(self) -> dict[str, int]:
        """LRU statistics: ``hits``, ``decodes``, ``size``, ``capacity``."""
        return self._cache.info()

    def coverage(self) -> str:
        idx = self.tile_index()
        if not idx:
            return f"no tiles{self.suffix} under {self.root / str(self.zoom)}"
        xs = [x for x, _ in idx]
        ys = [y for _, y in idx]
        t = TILE_SIZE
        lat_n, lon_w = pixel_to_latlon(min(xs) * t, min(ys) * t, self.zoom)
        lat_s, lon_e = pixel_to_latlon((max(xs) + 1) * t, (max(ys) + 1) * t, self.zoom)
        return (
            f"{len(idx)} tiles at zoom {self.zoom} under {self.root}, x {min(xs)}..{max(xs)}, "
            f"y {min(ys)}..{max(ys)} (lat {float(lat_s):.6f}..{float(lat_n):.6f}, lon "
            f"{float(lon_w):.6f}..{float(lon_e):.6f}; not necessarily all present)"
        )

    # ---- windows and crops
    def _tiles_of_window(self, gx0: int, gy0: int, w: int, h: int) -> list[tuple[int, int]]:
        t = self.tile_px
        return [
            (tx, ty)
            for ty in range(gy0 // t, (gy0 + h - 1) // t + 1)
            for tx in range(gx0 // t, (gx0 + w - 1) // t + 1)
        ]

    def missing_tiles(self, gx0: int, gy0: int, w: int, h: int) -> list[Path]:
        """Paths of the tiles a global pixel window needs that are not on disk."""
        return [
            self.tile_path(x, y)
            for x, y in self._tiles_of_window(gx0, gy0, w, h)
            if not self.has_tile(x, y)
        ]

    def read_window(
        self, gx0: int, gy0: int, width: int, height: int, fill_missing: bool = False
    ) -> np.ndarray:
        """The global pixel window ``[gx0, gx0 + width) x [gy0, gy0 + height)``, stitched.

        A tile that is not on disk raises :class:`SatelliteCoverageError`, or, with
        ``fill_missing``, leaves its part of the window black (zeros); a window with no tile
        at all raises in both cases.
        """
        gx0, gy0, width, height = int(gx0), int(gy0), int(width), int(height)
        t = self.tile_px
        out: np.ndarray | None = None
        for tx, ty in self._tiles_of_window(gx0, gy0, width, height):
            if fill_missing and not self.has_tile(tx, ty):
                continue
            tile = self.tile(tx, ty)
            if out is None:
                out = np.zeros((height, width, *tile.shape[2:]), tile.dtype)
            a0, a1 = max(gx0, tx * t), min(gx0 + width, (tx + 1) * t)
            b0, b1 = max(gy0, ty * t), min(gy0 + height, (ty + 1) * t)
            out[b0 - gy0 : b1 - gy0, a0 - gx0 : a1 - gx0] = tile[
                b0 - ty * t : b1 - ty * t, a0 - tx * t : a1 - tx * t
            ]
        if out is None:
            raise SatelliteCoverageError(
                f"global pixel window ({gx0}, {gy0}) {width} x {height} px: no tile of it is on "
                f"disk; {self.coverage()}"
            )
        return out

    def window_of(self, lat: float, lon: float, size_px: int) -> tuple[int, int]:
        """Top-left global pixel ``(gx0, gy0)`` of :meth:`crop`'s window."""
        px, py = latlon_to_pixel(float(lat), float(lon), self.zoom, self.scale)
        return _window_origin(float(px) - 0.5, float(py) - 0.5, _check_size(size_px))

    def covers(self, lat: float, lon: float, size_px: int) -> bool:
        gx0, gy0 = self.window_of(lat, lon, size_px)
        return not self.missing_tiles(gx0, gy0, int(size_px), int(size_px))

    def crop(self, lat: float, lon: float, size_px: int) -> SatCrop:
        s = _check_size(size_px)
        gx0, gy0 = self.window_of(lat, lon, s)
        missing = self.missing_tiles(gx0, gy0, s, s)
        if missing:
            shown = ", ".join(str(p) for p in missing[:3])
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise SatelliteCoverageError(
                f"satellite crop of {s} px around {_fmt_latlon(lat, lon)} leaves the coverage: "
                f"missing tile(s) {shown}{more}; {self.coverage()}"
            )
        img = self.read_window(gx0, gy0, s, s)
        # The window's centre (S - 1) / 2 is at continuous global pixel gx0 + S / 2.
        lat_c, lon_c = pixel_to_latlon(gx0 + s / 2.0, gy0 + s / 2.0, self.zoom, self.scale)
        src = f"{self.root}/{self.zoom}/{{x}}/{{y}}{self.suffix} window ({gx0}, {gy0}) {s} px"
        return _make_crop(img, (float(lat_c), float(lon_c)), self.zoom, self.scale, src)


# --------------------------------------------------------------------------- per-frame patches
PatchCentre = Literal["auto", "exact", "grid"]


class PatchMap:
    """HighlyAccurate's per-frame patches ``satmap/<date>/<drive>/<frame>.png``.

    A patch is ``patch_px`` (1280) square at zoom 18, scale 2, centred on the frame's GPS
    position. Where exactly that position lies (``centre``):

    * ``"exact"`` (real KITTI-CVL data, downloaded from a static-map API with
      ``center=lat,lon``): the GPS point is at the image centre, ``uv = c = (1280 - 1) / 2 =
      639.5`` (the static-map centre is the corner between pixels 639 and 640; SIBCL's code
      writes it as 640 in the COLMAP convention, i.e. 639.5 here), and ``center_latlon`` is
      the GPS lat/lon itself.
    * ``"grid"`` (the synthetic export, ``world.json`` ``satellite.satmap_centre``): the patch
      is cut from the global pixel grid with top-left global pixel
      ``(floor(px - 640 + 0.5), floor(py - 640 + 0.5))``, ``(px, py) = latlon_to_pixel(GPS)``;
      the reference pixel is still ``c = 639.5`` and ``center_latlon`` is the lat/lon of that
      grid corner, within half a pixel of the GPS point (which is at
      ``uv = (px - 0.5 - gx0, py - 0.5 - gy0)``).
    * ``"auto"``: ``"grid"`` when a ``world.json`` next to the ``satmap`` folder describes
      ``satmap_centre``, ``"exact"`` otherwise.

    ``root`` is the dataset root holding ``satmap/``, or the patch folder itself (then
    ``world.json`` is looked for in its parent).
    """

    def __init__(
        self,
        root: str | Path,
        zoom: int = 18,
        scale: int = 2,
        *,
        centre: PatchCentre = "auto",
        patch_px: int = PATCH_SIZE_PX,
    ) -> None:
        root = Path(root)
        if (root / "satmap").is_dir():
            self.root, self.satmap_dir = root, root / "satmap"
        elif root.is_dir() and not (root / "world.json").is_file():
            self.root, self.satmap_dir = root.parent, root  # the patch folder itself
        else:
            raise DataError(f"{root / 'satmap'}: satellite patch folder (KITTI-CVL) not found")
        self.zoom, self.scale, self.patch_px = int(zoom), int(scale), int(patch_px)
        if centre not in ("auto", "exact", "grid"):
            raise ValueError(f"centre must be 'auto', 'exact' or 'grid', got {centre!r}")
        if centre == "auto":
            centre = "grid" if self._world_says_grid() else "exact"
        self.centre: Literal["exact", "grid"] = centre  # type: ignore[assignment]

    def _world_says_grid(self) -> bool:
        path = self.root / "world.json"
        if not path.is_file():
            return False
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise DataError(f"{path}: not valid JSON ({err})") from err
        sat = doc.get("satellite", {}) if isinstance(doc, dict) else {}
        return isinstance(sat, dict) and "satmap_centre" in sat

    def patch_path(self, date: str, drive: str, frame_name: str) -> Path:
        name = frame_name if frame_name.lower().endswith(".png") else f"{frame_name}.png"
        return self.satmap_dir / date / drive / name

    def patch(self, date: str, drive: str, frame_name: str, lat: float, lon: float) -> SatCrop:
        """The frame's patch, georeferenced from its GPS ``lat, lon`` (degrees)."""
        path = self.patch_path(date, drive, frame_name)
        if not path.is_file():
            raise DataError(
                f"{path}: satellite patch of frame {date}/{drive}/{frame_name} not found"
            )
        img = _decode(path)
        p = self.patch_px
        if img.shape[:2] != (p, p):
            raise DataError(
                f"{path}: patch is {img.shape[1]} x {img.shape[0]} px, expected {p} x {p}"
            )
        if self.centre == "exact":
            ref = (float(lat), float(lon))
        else:
            px, py = latlon_to_pixel(float(lat), float(lon), self.zoom, self.scale)
            gx0 = math.floor(float(px) - p / 2.0 + 0.5)
            gy0 = math.floor(float(py) - p / 2.0 + 0.5)
            la, lo = pixel_to_latlon(gx0 + p / 2.0, gy0 + p / 2.0, self.zoom, self.scale)
            ref = (float(la), float(lo))
        return _make_crop(img, ref, self.zoom, self.scale, str(path))

    def crop_frame(
        self, date: str, drive: str, frame_name: str, lat: float, lon: float, size_px: int
    ) -> SatCrop:
        """:meth:`patch` then :meth:`center_crop` to ``size_px``."""
        return self.center_crop(self.patch(date, drive, frame_name, lat, lon), size_px)

    @staticmethod
    def center_crop(crop: SatCrop, size_px: int) -> SatCrop:
        """See the module function :func:`center_crop`."""
        return center_crop(crop, size_px)


# --------------------------------------------------------------------------- SIBCL grid tiles
GRID_NAME_RE = re.compile(
    r"^satellite_(?P<i>\d+)_lat_(?P<lat>[-+]?[0-9.]+(?:[eE][-+]?\d+)?)"
    r"_long_(?P<lon>[-+]?[0-9.]+(?:[eE][-+]?\d+)?)_zoom_(?P<zoom>\d+)"
    r"_size_(?P<w>\d+)x(?P<h>\d+)_scale_(?P<scale>\d+)\.png$"
)
GRID_NAME_FORMAT = "satellite_<i>_lat_<lat>_long_<lon>_zoom_<z>_size_<w>x<h>_scale_<s>.png"


@dataclass(frozen=True)
class GridTile:
    """One SIBCL grid tile: its file and the lat/lon of its centre ``uv = (W - 1) / 2``."""

    index: int
    path: Path
    lat: float
    lon: float
    zoom: int
    scale: int
    width_px: int  # image pixels: size * scale
    height_px: int


def parse_grid_name(path: str | Path) -> GridTile:
    """Parse ``satellite_<i>_lat_<lat>_long_<lon>_zoom_<z>_size_<w>x<h>_scale_<s>.png``."""
    path = Path(path)
    m = GRID_NAME_RE.match(path.name)
    if m is None:
        raise DataError(f"{path}: not a SIBCL grid tile name, expected {GRID_NAME_FORMAT}")
    try:
        lat, lon = float(m["lat"]), float(m["lon"])
    except ValueError as err:
        raise DataError(f"{path}: bad lat/lon in the name, expected {GRID_NAME_FORMAT}") from err
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
        raise DataError(f"{path}: lat {lat}, lon {lon} out of range in the tile name")
    s = int(m["scale"])
    return GridTile(
        int(m["i"]), path, lat, lon, int(m["zoom"]), s, int(m["w"]) * s, int(m["h"]) * s
    )


class GridTileMap(SatelliteMap):
    """SIBCL's KITTI satellite layout: ``satmap_<z>/satellite_<i>_lat_<lat>_long_<lon>_zoom_<z>
    _size_640x640_scale_2.png``, 1280 px tiles on a grid, each centred at its ``lat, lon``.

    Georeference: as for static-map downloads, the named lat/lon is at the image centre
    ``uv = (1280 - 1) / 2 = 639.5`` (SIBCL: ``satellite_ori_size / 2`` in the COLMAP
    convention) on a Web Mercator raster at (zoom, scale). SIBCL turns a frame's offset from
    the tile centre into pixels with local ellipsoid radii and a constant metres-per-pixel;
    here the offset is exact Mercator (``latlon_to_pixel`` differences), which differs from
    that by ~0.2 % of the offset (< 1 px anywhere in a tile).

    A frame is paired with the tile whose centre is nearest (in Mercator pixels, i.e. local
    metres; ties go to the lowest index), as SIBCL's ``kitti_cross_view_pair.py`` does with
    ENU distances. ``root`` is the ``satmap_<z>`` folder or a folder holding it.
    """

    def __init__(
        self, root: str | Path, zoom: int = 18, scale: int = 2, cache_tiles: int = 8
    ) -> None:
        root = Path(root)
        self.zoom, self.scale = int(zoom), int(scale)
        folder = root / f"satmap_{self.zoom}"
        self.folder = folder if folder.is_dir() else root
        if not self.folder.is_dir():
            raise DataError(f"{root}: SIBCL satellite tile folder (satmap_{self.zoom}) not found")
        pngs = sorted(p for p in self.folder.iterdir() if p.suffix.lower() == ".png")
        if not pngs:
            raise DataError(f"{self.folder}: no grid tiles ({GRID_NAME_FORMAT}) found")
        tiles = [parse_grid_name(p) for p in pngs]
        for t in tiles:
            if t.zoom != self.zoom or t.scale != self.scale or t.width_px != t.height_px:
                raise DataError(
                    f"{t.path}: expected zoom {self.zoom}, scale {self.scale} and a square "
                    f"size in the tile name (map opened with zoom {self.zoom}, scale {self.scale})"
                )
        self.tiles = sorted(tiles, key=lambda t: t.index)
        lat = np.array([t.lat for t in self.tiles])
        lon = np.array([t.lon for t in self.tiles])
        gx, gy = latlon_to_pixel(lat, lon, self.zoom, self.scale)
        self._centres_px = np.stack([gx, gy], -1)  # (N, 2) continuous global pixels
        self._cache = _LRU(cache_tiles)

    def __len__(self) -> int:
        return len(self.tiles)

    def nearest_tile(self, lat: float, lon: float) -> GridTile:
        gx, gy = latlon_to_pixel(float(lat), float(lon), self.zoom, self.scale)
        d2 = (self._centres_px[:, 0] - gx) ** 2 + (self._centres_px[:, 1] - gy) ** 2
        return self.tiles[int(np.argmin(d2))]

    def nearest(self, lat: float, lon: float) -> tuple[Path, float, float]:
        """``(path, lat_c, lon_c)`` of the tile whose centre is nearest to ``(lat, lon)``."""
        t = self.nearest_tile(lat, lon)
        return t.path, t.lat, t.lon

    def tile_by_name(self, name: str) -> GridTile:
        """The tile of a file name (e.g. from SIBCL's ``groundview_satellite_pair`` file)."""
        for t in self.tiles:
            if t.path.name == Path(name).name:
                return t
        raise DataError(f"{self.folder / Path(name).name}: grid tile not found")

    def image(self, tile: GridTile) -> np.ndarray:
        """The decoded tile image (cached), checked against the size in its name."""

        def load() -> np.ndarray:
            img = _decode(tile.path)
            if img.shape[:2] != (tile.height_px, tile.width_px):
                raise DataError(
                    f"{tile.path}: image is {img.shape[1]} x {img.shape[0]} px, expected "
                    f"{tile.width_px} x {tile.height_px} (size x scale in its name)"
                )
            return img

        return self._cache.get(tile.index, load)

    def cache_info(self) -> dict[str, int]:
        return self._cache.info()

    def _window_in(self, tile: GridTile, lat: float, lon: float, s: int) -> tuple[int, int]:
        gx, gy = latlon_to_pixel(float(lat), float(lon), self.zoom, self.scale)
        cx, cy = latlon_to_pixel(tile.lat, tile.lon, self.zoom, self.scale)
        c = (tile.width_px - 1) / 2.0
        return _window_origin(c + float(gx - cx), c + float(gy - cy), s)

    def _fits(self, tile: GridTile, x0: int, y0: int, s: int) -> bool:
        return x0 >= 0 and y0 >= 0 and x0 + s <= tile.width_px and y0 + s <= tile.height_px

    def covers(self, lat: float, lon: float, size_px: int) -> bool:
        s = _check_size(size_px)
        tile = self.nearest_tile(lat, lon)
        return self._fits(tile, *self._window_in(tile, lat, lon, s), s)

    def coverage(self) -> str:
        lat = [t.lat for t in self.tiles]
        lon = [t.lon for t in self.tiles]
        return (
            f"{len(self.tiles)} grid tiles of {self.tiles[0].width_px} px in {self.folder}, "
            f"centres lat {min(lat):.6f}..{max(lat):.6f}, lon {min(lon):.6f}..{max(lon):.6f}"
        )

    def crop_in_tile(self, tile: GridTile, lat: float, lon: float, size_px: int) -> SatCrop:
        """:meth:`crop` from a given tile (e.g. SIBCL's precomputed pairing)."""
        s = _check_size(size_px)
        x0, y0 = self._window_in(tile, lat, lon, s)
        if not self._fits(tile, x0, y0, s):
            raise SatelliteCoverageError(
                f"satellite crop of {s} px around {_fmt_latlon(lat, lon)} does not fit in the "
                f"nearest grid tile {tile.path} ({tile.width_px} px centred at "
                f"{_fmt_latlon(tile.lat, tile.lon)}; window top-left at pixel ({x0}, {y0})); "
                f"{self.coverage()}"
            )
        img = self.image(tile)[y0 : y0 + s, x0 : x0 + s].copy()
        c = (tile.width_px - 1) / 2.0
        cx, cy = latlon_to_pixel(tile.lat, tile.lon, self.zoom, self.scale)
        half = (s - 1) / 2.0
        la, lo = pixel_to_latlon(
            float(cx) + x0 + half - c, float(cy) + y0 + half - c, self.zoom, self.scale
        )
        src = f"{tile.path} window ({x0}, {y0}) {s} px"
        return _make_crop(img, (float(la), float(lo)), self.zoom, self.scale, src)

    def crop(self, lat: float, lon: float, size_px: int) -> SatCrop:
        return self.crop_in_tile(self.nearest_tile(lat, lon), lat, lon, size_px)


__all__ = [
    "GRID_NAME_FORMAT",
    "PATCH_SIZE_PX",
    "GridTile",
    "GridTileMap",
    "PatchMap",
    "SatCrop",
    "SatelliteCoverageError",
    "SatelliteMap",
    "XyzTileMap",
    "center_crop",
    "parse_grid_name",
]
