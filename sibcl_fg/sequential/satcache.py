"""Satellite GaFE features per cached window of the tile map, sliced for every crop inside it.

Consecutive frames of a drive share their satellite features: they are computed once per
``window_px`` window on a ``step_px`` grid of the map's global pixels and sliced for each crop
(whose origin lies on the model's coarsest feature stride), so a crop never needs its own
GaFE pass while it stays inside a cached window.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import numpy as np
import torch

from sibcl_fg.config import ConfigError, check_range
from sibcl_fg.data.satmap import SatCrop, SatelliteCoverageError, XyzTileMap, window_crop
from sibcl_fg.geometry.geodesy import latlon_to_pixel


class SatFeatureCache:
    """Satellite GaFE features per ``window_px`` window of the tile map, sliced per crop.

    A crop of side ``S`` with its top-left global pixel ``(gx0, gy0)`` on the coarsest stride
    lies inside the window whose origin is ``(gx0, gy0)`` floored to ``step_px`` (the config
    checks ``window_px >= S + step_px - 1``). Windows that leave the tile coverage are filled
    black; a crop with no tile at all raises :class:`SatelliteCoverageError`.
    """

    def __init__(
        self,
        model: Any,
        tiles: XyzTileMap,
        window_px: int,
        step_px: int,
        device: torch.device,
        capacity: int = 4,
    ) -> None:
        # SmoothConfig checks these at load; a cache made directly must not divide by zero
        check_range("sat_window_px", window_px, ge=1)
        check_range("sat_window_step_px", step_px, ge=1, le=window_px)
        check_range("sat_cache_windows", capacity, ge=1)
        self.model = model
        self.tiles = tiles
        self.window_px = int(window_px)
        self.step_px = int(step_px)
        self.device = device
        self.capacity = int(capacity)
        self.stride = max(model.cfg.strides) if model is not None else 16
        if self.window_px % self.stride or self.step_px % self.stride:
            raise ConfigError(
                f"sat_window_px={window_px} and sat_window_step_px={step_px} must be multiples "
                f"of the coarsest stride {self.stride}"
            )
        self._windows: OrderedDict[tuple[int, int], tuple[np.ndarray, Any]] = OrderedDict()
        self.computed = 0
        self.hits = 0
        self.gafe_ms = 0.0

    def crop_origin(self, lat: float, lon: float, size_px: int) -> tuple[int, int]:
        """Top-left global pixel of the ``size_px`` crop centred nearest to (lat, lon), on the
        coarsest stride."""
        px, py = latlon_to_pixel(float(lat), float(lon), self.tiles.zoom, self.tiles.scale)
        s = self.stride
        return (
            int(round((float(px) - size_px / 2.0) / s)) * s,
            int(round((float(py) - size_px / 2.0) / s)) * s,
        )

    def _window(self, wx: int, wy: int) -> tuple[np.ndarray, Any]:
        key = (wx, wy)
        if key in self._windows:
            self._windows.move_to_end(key)
            self.hits += 1
            return self._windows[key]
        img = self.tiles.read_window(wx, wy, self.window_px, self.window_px, fill_missing=True)
        levels = None
        if self.model is not None:
            t0 = time.perf_counter()
            x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float() / 255.0
            with torch.no_grad():
                levels = self.model.satellite_features(x[None].to(self.device))
            self.gafe_ms += (time.perf_counter() - t0) * 1e3
        self.computed += 1
        self._windows[key] = (img, levels)
        while len(self._windows) > self.capacity:
            self._windows.popitem(last=False)
        return img, levels

    def crop(self, lat: float, lon: float, size_px: int) -> tuple[SatCrop, Any]:
        """The crop around (lat, lon) and its GaFE levels (None without a model)."""
        S = int(size_px)
        gx0, gy0 = self.crop_origin(lat, lon, S)
        wx = (gx0 // self.step_px) * self.step_px
        wy = (gy0 // self.step_px) * self.step_px
        img, levels = self._window(wx, wy)
        ox, oy = gx0 - wx, gy0 - wy
        crop_img = img[oy : oy + S, ox : ox + S]
        if not crop_img.any():
            raise SatelliteCoverageError(
                f"satellite crop at global pixel ({gx0}, {gy0}) {S} px: no tile on disk "
                f"({self.tiles.coverage()})"
            )
        crop = window_crop(
            np.ascontiguousarray(crop_img), gx0, gy0, self.tiles.zoom, self.tiles.scale,
            f"{self.tiles.root} window ({gx0}, {gy0}) {S} px",
        )  # fmt: skip
        sliced = None
        if levels is not None:
            sliced = []
            for (f, a), s in zip(levels, self.model.cfg.strides, strict=True):
                ys, xs = slice(oy // s, (oy + S) // s), slice(ox // s, (ox + S) // s)
                sliced.append((f[..., ys, xs], a[..., ys, xs]))
        return crop, sliced

    def stats(self) -> dict[str, int]:
        """``{"windows_computed", "hits"}`` so far."""
        return {"windows_computed": self.computed, "hits": self.hits}


__all__ = ["SatFeatureCache"]
