"""Write a synthetic world's satellite imagery in SIBCL's own KITTI layout (grid tiles).

SIBCL (``kitti_data_process/``) downloads overlapping 1280 x 1280 px static-map images
(``size=640x640&scale=2`` at zoom 18) centred on a list of grid points and pairs each frame
with the tile whose centre is nearest. Layout written under ``out_dir``::

    satmap_<z>/satellite_<i>_lat_<lat>_long_<lon>_zoom_<z>_size_<w>x<h>_scale_<s>.png
    satellite_gps_center.npy          (N, 3) float64 lat, lon, alt of the tile centres (SIBCL
                                      keeps it under raw_data/; written at ``split_subdir/..``)
    raw_data/kitti_split/{train,val,test}_files.txt   <date>/<drive>/<frame>.png per line

Grid: tile centres are global pixel *corners* ``(gx, gy)`` (integers, geodesy convention) on a
regular lattice with spacing ``stride_px`` starting ``W / 2`` inside the north-west corner of
the source's bounding box; the tile is the global pixel window
``[gx - W/2, gx + W/2)``, so its centre ``uv = (W - 1) / 2`` is exactly at
``pixel_to_latlon(gx, gy)``, the lat/lon written in its name (Python ``repr``: the float
round-trips). Only tiles that the source covers entirely are written; their index ``i`` runs
row-major (north to south, west to east). ``GridTileMap`` reads them back.

Splits: from the world's HighlyAccurate-style split files (``train``, ``val`` and
``test1`` -> SIBCL's ``train``, ``val``, ``test``; the fixed offsets of the test lines are
dropped, SIBCL draws its own). With ``link_raw_from`` the ``raw_data/<date>`` folders of a
world are symlinked into ``out_dir/raw_data`` so that ``out_dir`` is a complete SIBCL root.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.satmap import XyzTileMap
from sibcl_fg.geometry.geodesy import pixel_to_latlon
from sibcl_fg.io import atomic_write_bytes, atomic_write_text
from sibcl_fg.synth.satellite_sim import SatMosaic

log = logging.getLogger(__name__)

SIBCL_SPLITS = {"train": "train", "val": "val", "test": "test1"}
"""SIBCL split -> the synthetic world's split file it is made from."""


@dataclass
class SibclGrid:
    """What :func:`write_sibcl_grid` wrote."""

    root: Path
    tile_dir: Path
    tiles: list[Path] = field(default_factory=list)
    centres_latlon: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    split_files: dict[str, Path] = field(default_factory=dict)


def grid_tile_name(i: int, lat: float, lon: float, zoom: int, size_px: int, scale: int) -> str:
    """SIBCL's file name of grid tile ``i`` (``size_px`` image pixels, i.e. ``size_px / scale``
    in the name)."""
    s = size_px // scale
    return (
        f"satellite_{int(i)}_lat_{float(lat)!r}_long_{float(lon)!r}_zoom_{int(zoom)}"
        f"_size_{s}x{s}_scale_{int(scale)}.png"
    )


class _MosaicSource:
    def __init__(self, sat: SatMosaic) -> None:
        self.sat, self.zoom, self.scale = sat, sat.zoom, sat.scale

    def blocks(self) -> list[tuple[int, int, int, int]]:
        h, w = self.sat.shape
        return [(self.sat.px0, self.sat.py0, self.sat.px0 + w, self.sat.py0 + h)]

    def covered(self, gx0: int, gy0: int, w: int, h: int) -> bool:
        ((x0, y0, x1, y1),) = self.blocks()
        return gx0 >= x0 and gy0 >= y0 and gx0 + w <= x1 and gy0 + h <= y1

    def window(self, gx0: int, gy0: int, w: int, h: int) -> np.ndarray:
        return self.sat.crop(gx0, gy0, w, h)[0]


class _TileSource:
    def __init__(self, tiles: XyzTileMap) -> None:
        self.map, self.zoom, self.scale = tiles, tiles.zoom, tiles.scale

    def blocks(self) -> list[tuple[int, int, int, int]]:
        idx = self.map.tile_index()
        if not idx:
            raise DataError(f"{self.map.root}: no XYZ tiles to cut SIBCL grid tiles from")
        t = self.map.tile_px
        xs, ys = [x for x, _ in idx], [y for _, y in idx]
        return [(min(xs) * t, min(ys) * t, (max(xs) + 1) * t, (max(ys) + 1) * t)]

    def covered(self, gx0: int, gy0: int, w: int, h: int) -> bool:
        return not self.map.missing_tiles(gx0, gy0, w, h)

    def window(self, gx0: int, gy0: int, w: int, h: int) -> np.ndarray:
        return self.map.read_window(gx0, gy0, w, h)


def _source(src: Any, zoom: int, scale: int) -> tuple[Any, Path | None]:
    """(source, world root or None) from a SatMosaic, a tiles root or a world root."""
    if isinstance(src, SatMosaic):
        return _MosaicSource(src), None
    path = Path(src)
    if (path / "tiles").is_dir():
        return _TileSource(XyzTileMap(path / "tiles", zoom, scale, cache_tiles=64)), path
    if (path / str(zoom)).is_dir():
        world = path.parent if (path.parent / "world.json").is_file() else None
        return _TileSource(XyzTileMap(path, zoom, scale, cache_tiles=64)), world
    raise DataError(
        f"{path}: expected a synthetic world root (with tiles/) or an XYZ tile root (with {zoom}/)"
    )


def _split_keys(path: Path) -> list[str]:
    if not path.is_file():
        raise DataError(f"{path}: split file not found")
    keys = []
    for n, line in enumerate(path.read_text().splitlines()):
        parts = line.split()
        if not parts:
            continue
        if parts[0].count("/") != 2 or not parts[0].endswith(".png"):
            raise DataError(f"{path}:{n + 1}: expected '<date>/<drive>/<frame>.png', got {line!r}")
        keys.append(parts[0])
    return keys


def write_sibcl_grid(
    mosaic_or_tiles_root: SatMosaic | str | Path,
    out_dir: str | Path,
    *,
    zoom: int = 18,
    scale: int = 2,
    tile_px: int = 1280,
    stride_px: int = 640,
    world_root: str | Path | None = None,
    split_subdir: str = "raw_data/kitti_split",
    link_raw_from: str | Path | None = None,
    png_compression: int = 1,
) -> SibclGrid:
    """Cut SIBCL grid tiles (``tile_px`` square, centres ``stride_px`` apart) from a synthetic
    world's satellite and write them, with SIBCL split files, under ``out_dir``.

    ``mosaic_or_tiles_root``: a :class:`SatMosaic`, an XYZ tile root (``{z}/{x}/{y}.png``) or
    a synthetic world root (its ``tiles/``; then also the default ``world_root``). Split files
    are written when ``world_root`` (default: the world root, if known) has
    ``{train,val,test1}_files.txt``. ``link_raw_from``: a world root whose
    ``raw_data/<date>`` folders are symlinked into ``out_dir/raw_data``.
    """
    if tile_px % 2 or tile_px % scale or stride_px < 1:
        raise ValueError(
            f"tile_px must be even and a multiple of scale, stride_px >= 1; got "
            f"{tile_px}, {stride_px}"
        )
    src, world = _source(mosaic_or_tiles_root, zoom, scale)
    world = Path(world_root) if world_root is not None else world
    out = Path(out_dir)
    tile_dir = out / f"satmap_{zoom}"
    tile_dir.mkdir(parents=True, exist_ok=True)
    paths, centres = _write_tiles(src, tile_dir, zoom, scale, tile_px, stride_px, png_compression)
    if not paths:
        raise DataError(f"{mosaic_or_tiles_root}: no {tile_px} px grid tile fits in the coverage")
    grid = SibclGrid(out, tile_dir, paths, np.asarray(centres, np.float64))
    split_dir = out / split_subdir
    gps = np.concatenate([grid.centres_latlon, np.zeros((len(paths), 1))], axis=1)
    split_dir.parent.mkdir(parents=True, exist_ok=True)
    np.save(split_dir.parent / "satellite_gps_center.npy", gps)
    if world is not None and all(
        (world / f"{v}_files.txt").is_file() for v in SIBCL_SPLITS.values()
    ):
        for name, theirs in SIBCL_SPLITS.items():
            keys = _split_keys(world / f"{theirs}_files.txt")
            grid.split_files[name] = atomic_write_text(
                split_dir / f"{name}_files.txt", "".join(f"{k}\n" for k in keys)
            )
    if link_raw_from is not None:
        _link_raw_data(Path(link_raw_from) / "raw_data", out / "raw_data")
    log.info("wrote %d SIBCL grid tiles to %s", len(paths), tile_dir)
    return grid


def _write_tiles(
    src: Any,
    tile_dir: Path,
    zoom: int,
    scale: int,
    tile_px: int,
    stride_px: int,
    png_compression: int,
) -> tuple[list[Path], list[tuple[float, float]]]:
    """Every grid tile the source covers entirely, row-major; (paths, centres lat/lon)."""
    half = tile_px // 2
    centres: list[tuple[float, float]] = []
    paths: list[Path] = []
    for bx0, by0, bx1, by1 in src.blocks():
        gys = range(by0 + half, by1 - half + 1, stride_px)
        gxs = range(bx0 + half, bx1 - half + 1, stride_px)
        for gy in gys:
            for gx in gxs:
                if not src.covered(gx - half, gy - half, tile_px, tile_px):
                    continue
                lat, lon = pixel_to_latlon(float(gx), float(gy), zoom, scale)
                lat, lon = float(lat), float(lon)
                img = src.window(gx - half, gy - half, tile_px, tile_px)
                name = grid_tile_name(len(paths), lat, lon, zoom, tile_px, scale)
                ok, buf = cv2.imencode(
                    ".png",
                    np.ascontiguousarray(img[..., ::-1]),
                    [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)],
                )
                if not ok:
                    raise RuntimeError(f"PNG encoding of {name} failed")
                paths.append(atomic_write_bytes(tile_dir / name, buf.tobytes()))
                centres.append((lat, lon))
    return paths, centres


def _link_raw_data(raw_src: Path, raw_dst: Path) -> None:
    """Symlink each ``raw_data/<date>`` folder of a world into ``raw_dst`` (existing kept)."""
    if not raw_src.is_dir():
        raise DataError(f"{raw_src}: raw_data folder to link not found")
    for date_dir in sorted(p for p in raw_src.iterdir() if p.is_dir()):
        dst = raw_dst / date_dir.name
        if dst.exists() or dst.is_symlink():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(date_dir.resolve(), dst, target_is_directory=True)


__all__ = ["SIBCL_SPLITS", "SibclGrid", "grid_tile_name", "write_sibcl_grid"]
