"""SIBCL's satellite grid tiles: ``satmap_18/satellite_<i>_lat_<lat>_long_<lon>_zoom_18_size_
640x640_scale_2.png`` (1280 px centred at ``lat, lon``), a frame paired with the tile whose
centre is nearest (:class:`GridTileMap`; :func:`parse_grid_name` reads a tile's name).

Conventions: :mod:`sibcl_fg.data.satmap`, which re-exports these names.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.satcrop import (
    _LRU,
    SatCrop,
    SatelliteCoverageError,
    SatelliteMap,
    _check_size,
    _decode,
    _fmt_latlon,
    _make_crop,
    _window_origin,
)
from sibcl_fg.geometry.geodesy import (
    latlon_to_pixel,
    pixel_to_latlon,
)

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


__all__ = ["GRID_NAME_FORMAT", "GRID_NAME_RE", "GridTile", "GridTileMap", "parse_grid_name"]
