"""Satellite crops: :class:`SatCrop` (an image on the map's Web Mercator pixel grid and its
georeference), the crop helpers, a decoded-image LRU cache and the :class:`SatelliteMap`
interface every map implements.

The conventions (pixel centres, reference point, the affine local frame of a crop) are those of
:mod:`sibcl_fg.data.satmap`, which re-exports these names; a crop leaving a map's coverage
raises :class:`SatelliteCoverageError`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.geometry.geodesy import (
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


__all__ = [
    "PATCH_SIZE_PX",
    "SatCrop",
    "SatelliteCoverageError",
    "SatelliteMap",
    "center_crop",
]
