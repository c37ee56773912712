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

The crop and the map interface are in :mod:`sibcl_fg.data.satcrop`, the grid tiles in
:mod:`sibcl_fg.data.satgrid`; their names are importable from here.

Every bad input raises :class:`~sibcl_fg.data.oxts.DataError` (a crop leaving the coverage:
its subclass :class:`SatelliteCoverageError`) naming the file or the point and what was
expected.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.satcrop import (
    _LRU,
    PATCH_SIZE_PX,
    SatCrop,
    SatelliteCoverageError,
    SatelliteMap,
    _check_size,
    _decode,
    _fmt_latlon,
    _make_crop,
    _window_origin,
    center_crop,
)
from sibcl_fg.data.satgrid import GRID_NAME_FORMAT, GridTile, GridTileMap, parse_grid_name
from sibcl_fg.geometry.geodesy import (
    TILE_SIZE,
    latlon_to_pixel,
    pixel_to_latlon,
)


# --------------------------------------------------------------------------- crops
def window_crop(
    image: np.ndarray, gx0: int, gy0: int, zoom: int, scale: int, source: str
) -> SatCrop:
    """The :class:`SatCrop` of ``image``, a square window of the map's pixel grid (zoom
    ``zoom``, tile scale ``scale``) whose top-left pixel is the global pixel ``(gx0, gy0)``
    (e.g. a slice of :meth:`XyzTileMap.read_window`); ``source`` names it in messages."""
    s = int(image.shape[1])
    # The window's centre (S - 1) / 2 is at continuous global pixel gx0 + S / 2.
    lat_c, lon_c = pixel_to_latlon(gx0 + s / 2.0, gy0 + s / 2.0, zoom, scale)
    return _make_crop(image, (float(lat_c), float(lon_c)), zoom, scale, source)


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
        src = f"{self.root}/{self.zoom}/{{x}}/{{y}}{self.suffix} window ({gx0}, {gy0}) {s} px"
        return window_crop(img, gx0, gy0, self.zoom, self.scale, src)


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
    "window_crop",
]
