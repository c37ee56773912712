"""A misregistered region of the satellite mosaic: content inside moves by the shift, the rest
and the truth rasters stay."""

from __future__ import annotations

import numpy as np
import pytest

from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel, meters_per_pixel
from sibcl_fg.synth.misregister import Misregistration, misregister
from sibcl_fg.synth.satellite_sim import SatMosaic

LAT0, LON0 = 49.0, 8.4
ZOOM, SCALE = 18, 2


def _mosaic(frame: LocalFrame, size: int = 600) -> SatMosaic:
    px, py = latlon_to_pixel(LAT0, LON0, ZOOM, SCALE)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
    cls = rng.integers(0, 5, (size, size), dtype=np.uint8)
    alt = np.zeros((size, size), np.float32)
    return SatMosaic(img, cls, alt, int(px) - size // 2, int(py) - size // 2, ZOOM, SCALE)


def test_region_content_moves_by_the_shift():
    frame = LocalFrame(LAT0, LON0, 100.0)
    sat = _mosaic(frame)
    gamma = float(meters_per_pixel(LAT0, ZOOM, SCALE))  # m per pixel (local metres: ground)
    m = Misregistration.parse([-20, -20, 30, 25, 2.0, -1.0])
    out = misregister(sat, frame, m)
    dc, dr = round(2.0 / gamma), round(1.0 / gamma)  # east -> +column, south -> +row
    assert dc > 0 and dr > 0
    c, r = 300, 300  # the origin's pixel, inside the region
    np.testing.assert_array_equal(out.image[r + dr, c + dc], sat.image[r, c])
    # outside the region and the truth rasters: unchanged
    np.testing.assert_array_equal(out.image[:100], sat.image[:100])
    np.testing.assert_array_equal(out.class_id, sat.class_id)
    changed = np.any(out.image != sat.image, -1)
    rows, cols = np.nonzero(changed)
    extent_m = (np.ptp(cols) + 1) * gamma, (np.ptp(rows) + 1) * gamma
    assert abs(extent_m[0] - 50) < 1.0 and abs(extent_m[1] - 45) < 1.0


@pytest.mark.parametrize("bad", [[1, 2, 3], [0, 0, 0, 10, 1, 1], [0, 0, 10, 10, float("nan"), 0]])
def test_bad_misregistration_is_refused(bad):
    with pytest.raises(ValueError, match="misregistration"):
        Misregistration.parse(bad)
