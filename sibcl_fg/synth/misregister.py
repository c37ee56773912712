"""A locally misregistered satellite map: the imagery of one region shifted against the world.

Real orthophotos are stitched from flights and tiles whose registration differs by metres in
places. :func:`misregister` moves the image content of a rectangle of the town's local frame
by a given east / north offset (whole pixels; the truth rasters stay where the world is), so
that the fixes inside the region are offset by it, which the fusion's map-bias variable is to
absorb.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel

from .satellite_sim import SatMosaic


@dataclasses.dataclass(frozen=True)
class Misregistration:
    """A rectangle of the town's local frame whose imagery is shifted."""

    east0_m: float  # m, the rectangle (local frame of the main town)
    north0_m: float  # m
    east1_m: float  # m
    north1_m: float  # m
    shift_east_m: float  # m, where the imagery appears relative to the world
    shift_north_m: float  # m

    @classmethod
    def parse(cls, values: Sequence[float]) -> Misregistration:
        """From ``(east0, north0, east1, north1, shift_east, shift_north)`` (m); ValueError
        on a wrong count, a non-finite number or an empty rectangle."""
        v = [float(x) for x in values]
        if len(v) != 6 or not all(np.isfinite(v)):
            raise ValueError(
                "misregistration: expected 6 finite numbers east0,north0,east1,north1,"
                f"shift_east,shift_north (m), got {values!r}"
            )
        if v[2] <= v[0] or v[3] <= v[1]:
            raise ValueError(f"misregistration: empty rectangle {v[:4]} (need east1 > east0, "
                             "north1 > north0)")  # fmt: skip
        return cls(*v)


def _pixel(sat: SatMosaic, frame: LocalFrame, east_m: float, north_m: float) -> np.ndarray:
    """Mosaic pixel (column, row) (continuous) of a local-frame point."""
    lat, lon, _ = frame.to_latlon(np.array([east_m, north_m]))
    px, py = latlon_to_pixel(float(lat), float(lon), sat.zoom, sat.scale)
    return np.array([float(px) - sat.px0, float(py) - sat.py0])


def misregister(sat: SatMosaic, frame: LocalFrame, m: Misregistration) -> SatMosaic:
    """A copy of ``sat`` whose image inside the rectangle shows what lies ``shift`` away: a
    feature at world point p appears at p + shift there (rounded to whole pixels)."""
    c0, r1 = _pixel(sat, frame, m.east0_m, m.north0_m)  # south-west corner: larger row
    c1, r0 = _pixel(sat, frame, m.east1_m, m.north1_m)
    o = _pixel(sat, frame, 0.0, 0.0)
    d = _pixel(sat, frame, m.shift_east_m, m.shift_north_m) - o
    dc, dr = int(round(d[0])), int(round(d[1]))
    h, w = sat.shape
    rows = np.arange(max(int(np.floor(r0)), 0), min(int(np.ceil(r1)), h))
    cols = np.arange(max(int(np.floor(c0)), 0), min(int(np.ceil(c1)), w))
    image = sat.image.copy()
    if len(rows) and len(cols):
        src_r = np.clip(rows - dr, 0, h - 1)
        src_c = np.clip(cols - dc, 0, w - 1)
        image[np.ix_(rows, cols)] = sat.image[np.ix_(src_r, src_c)]
    return dataclasses.replace(sat, image=image)


__all__ = ["Misregistration", "misregister"]
