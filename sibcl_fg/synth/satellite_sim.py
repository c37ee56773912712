"""The satellite view of a town: one north-up mosaic on the global Web Mercator pixel grid.

Geometry: the mosaic covers every XYZ tile (``256 * scale`` px, zoom ``zoom``) that overlaps
``town.extent``. Mosaic pixel ``(row r, col c)`` is global pixel ``(px0 + c, py0 + r)``; its
centre ``(px0 + c + 0.5, py0 + r + 0.5)`` (geodesy convention: pixel ``i`` covers ``[i, i+1)``)
is mapped to local metres with :meth:`LocalFrame.from_pixel`, exactly affine in the town's
frame, and a ray is cast straight down from above the highest object. Pixels outside the town
(rays that hit nothing) are class ``void``, altitude NaN, and a flat grey in the image.

Two renderings come from the same downward rays:

* ``image``: what a satellite provider serves. The scene holds the *satellite's* cars
  (``town.satellite_cars``, not the drives' parked cars, and no moving cars), the
  ``SATELLITE_APPEARANCE`` colours (other season, other materials' tints), sun shading with
  cast shadows (one shadow ray per pixel towards the sun), then the domain gap: exposure and
  colour grading (white balance, gamma, contrast, saturation, haze), a lower effective
  resolution (area-downsampled by ``effective_res_factor`` and upsampled back), blur, sensor
  noise, JPEG artefacts, and an optional global misregistration: with
  ``misregistration_m = (de, dn)`` the image content appears ``de`` m east and ``dn`` m north
  of where its georeference puts it.
* the truth rasters: the *drive's* world (parked cars included) with no domain gap and no
  misregistration: ``class_id`` (uint8, :data:`~sibcl_fg.synth.world.CLASSES`) and
  ``alt_m``, the top-surface altitude in the OXTS ``alt`` frame (local z + ``frame.alt0``).
  Poles and sign plates, thinner than a pixel, are written into every pixel they touch, so
  that no surface of the world lies above the truth's top surface.

Cost: two ray casters (truth and satellite world), one downward ray per pixel for each and one
shadow ray per lit pixel; ~40 s for a 500 m town with 150 m margins (4608 x 4608 px) on 2 cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sibcl_fg.geometry.geodesy import TILE_SIZE, LocalFrame, pixel_to_latlon
from sibcl_fg.synth.materials import SATELLITE_APPEARANCE, albedo
from sibcl_fg.synth.scene import SIGN_SIZE_M, SIGN_THICKNESS_M, Hits, SceneCaster
from sibcl_fg.synth.world import CLASSES, Town

VOID_GREY = 0.45
"""Linear grey shown where the satellite sees nothing of the town."""


@dataclass
class SatelliteConfig:
    """How the satellite image is taken and degraded. Angles in degrees."""

    zoom: int = 18
    scale: int = 2  # tile scale: 512 px tiles
    blur_sigma_px: float = 1.0  # px, Gaussian blur at the output resolution
    effective_res_factor: float = 1.6  # >= 1: the sensor's ground sample is this many px
    jpeg_quality: int = 55  # 0..100, cv2.IMWRITE_JPEG_QUALITY
    exposure: float = 1.05  # multiplies the linear radiance
    gain_rgb: tuple[float, float, float] = (1.03, 1.0, 0.95)  # white balance per channel
    gamma: float = 0.9  # output = linear ** (gamma / 2.2) before contrast
    contrast: float = 0.88  # around mid grey
    saturation: float = 0.85  # 1 = unchanged (the satellite appearance is already less vivid)
    haze: float = 0.06  # mix with a blue-grey veil (atmosphere)
    haze_rgb: tuple[float, float, float] = (0.62, 0.68, 0.78)
    noise_sigma: float = 0.008  # sensor noise (std, 0..1 units) before quantisation
    ambient: float = 0.4  # share of sky light: what a shadowed surface still receives
    sun_elevation_deg: float = 48.0
    sun_azimuth_deg: float = 155.0  # compass: clockwise from north (155 = south-south-east)
    misregistration_m: tuple[float, float] = (0.0, 0.0)  # m east, north, global shift
    seed: int = 0  # used when render_satellite gets no rng
    chunk_px: int = 512  # px, side of the ray-casting chunks
    full_res_render: bool = True  # cast one ray per output px (else per effective px: faster)

    @property
    def sun_dir_enu(self) -> np.ndarray:
        """Unit vector towards the sun (ENU)."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@dataclass
class SatMosaic:
    """A north-up satellite mosaic and its truth rasters on the global pixel grid.

    Pixel ``(r, c)`` is global Web Mercator pixel ``(px0 + c, py0 + r)`` at ``(zoom, scale)``;
    its centre is at continuous global coordinates ``(px0 + c + 0.5, py0 + r + 0.5)``.
    """

    image: np.ndarray  # (H, W, 3) uint8 RGB
    class_id: np.ndarray  # (H, W) uint8 CLASSES ids of the top surface (drive's world)
    alt_m: np.ndarray  # (H, W) float32 m, top-surface altitude (OXTS alt frame), NaN: none
    px0: int  # global pixel column of the top-left pixel
    py0: int  # global pixel row of the top-left pixel
    zoom: int
    scale: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.class_id.shape  # type: ignore[return-value]

    @property
    def tile_px(self) -> int:
        return TILE_SIZE * self.scale

    def tiles(self) -> list[tuple[int, int]]:
        """XYZ indices ``(x, y)`` of the tiles the mosaic covers (all whole), row-major."""
        t = self.tile_px
        h, w = self.shape
        xs = range(self.px0 // t, (self.px0 + w) // t)
        ys = range(self.py0 // t, (self.py0 + h) // t)
        return [(x, y) for y in ys for x in xs]

    def crop(
        self, gx0: int, gy0: int, width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image, class and altitude of the global pixel box ``[gx0, gx0+w) x [gy0, gy0+h)``.

        Parts outside the mosaic are black (image), ``void`` (class) and NaN (altitude).
        """
        img = np.zeros((height, width, 3), np.uint8)
        cls = np.full((height, width), CLASSES["void"], np.uint8)
        alt = np.full((height, width), np.nan, np.float32)
        h, w = self.shape
        c0, r0 = gx0 - self.px0, gy0 - self.py0
        a0, b0 = max(c0, 0), max(r0, 0)
        a1, b1 = min(c0 + width, w), min(r0 + height, h)
        if a1 > a0 and b1 > b0:
            dst = (slice(b0 - r0, b1 - r0), slice(a0 - c0, a1 - c0))
            src = (slice(b0, b1), slice(a0, a1))
            img[dst] = self.image[src]
            cls[dst] = self.class_id[src]
            alt[dst] = self.alt_m[src]
        return img, cls, alt

    def tile(self, x: int, y: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image, class and altitude of XYZ tile ``(x, y)``."""
        t = self.tile_px
        return self.crop(x * t, y * t, t, t)

    def pixel_latlon(self, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 lat/lon of the centres of mosaic pixels ``(r, c)``."""
        return pixel_to_latlon(
            np.asarray(c) + self.px0 + 0.5, np.asarray(r) + self.py0 + 0.5, self.zoom, self.scale
        )


def mosaic_bounds(
    town: Town, frame: LocalFrame, zoom: int, scale: int
) -> tuple[int, int, int, int]:
    """``(px0, py0, width, height)``: the tile-aligned global pixel box covering the town."""
    xmin, ymin, xmax, ymax = town.extent
    px, py = frame.to_pixel(np.array([[xmin, ymax], [xmax, ymin]], dtype=np.float64), zoom, scale)
    t = TILE_SIZE * scale
    px0 = int(math.floor(px[0] / t)) * t
    py0 = int(math.floor(py[0] / t)) * t
    px1 = int(math.ceil(px[1] / t)) * t
    py1 = int(math.ceil(py[1] / t)) * t
    return px0, py0, px1 - px0, py1 - py0


def _scene_z_range(town: Town) -> tuple[float, float]:
    """(lowest, highest) z (m) of anything in the town, with margins."""
    hz = town.terrain.heights_m
    lo, hi = float(np.nanmin(hz)), float(np.nanmax(hz))
    b = town.buildings
    if len(b.height_m):
        hi = max(hi, float(np.max(np.asarray(b.base_z_m) + np.asarray(b.height_m))))
    tr = town.trees
    if len(tr.xy):
        hi = max(
            hi,
            float(np.nanmax(hz)) + float(np.max(tr.trunk_height_m + 2 * tr.canopy_half_height_m)),
        )
    p = town.poles
    if len(p.xy):
        hi = max(hi, float(np.nanmax(hz)) + float(np.max(p.height_m)) + 1.0)
    return lo - 5.0, hi + 20.0


def _grade(rgb: np.ndarray, cfg: SatelliteConfig) -> np.ndarray:
    """Linear radiance (..., 3) -> display values in [0, 1] with the satellite's colour grading."""
    x = rgb * (cfg.exposure * np.asarray(cfg.gain_rgb, np.float32))
    x = np.clip(x, 0.0, None) ** (cfg.gamma / 2.2)
    lum = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = lum[..., None] + cfg.saturation * (x - lum[..., None])
    x = 0.5 + cfg.contrast * (x - 0.5)
    x = (1.0 - cfg.haze) * x + cfg.haze * np.asarray(cfg.haze_rgb, np.float32)
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def _chunks(h: int, w: int, step: int) -> list[tuple[int, int, int, int]]:
    return [
        (r, c, min(step, h - r), min(step, w - c))
        for r in range(0, h, step)
        for c in range(0, w, step)
    ]


def _down_rays(
    frame: LocalFrame,
    gpx: np.ndarray,
    gpy: np.ndarray,
    zoom: int,
    scale: int,
    z_top: float,
    shift: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    xy = frame.from_pixel(gpx, gpy, zoom, scale).reshape(-1, 2)
    origins = np.empty((len(xy), 3), np.float64)
    origins[:, 0] = xy[:, 0] - shift[0]
    origins[:, 1] = xy[:, 1] - shift[1]
    origins[:, 2] = z_top
    dirs = np.zeros_like(origins)
    dirs[:, 2] = -1.0
    return origins, dirs


@dataclass(frozen=True)
class _View:
    """The straight-down view of a mosaic: its global pixel box and where the rays start."""

    frame: LocalFrame
    px0: int  # global pixel column of the top-left pixel
    py0: int  # global pixel row of the top-left pixel
    width: int  # px
    height: int  # px
    zoom: int
    scale: int
    z_top: float  # m, local z the rays start from (above everything)
    max_range: float  # m, ray length (down to below the lowest terrain)

    def rays(
        self, gpx: np.ndarray, gpy: np.ndarray, shift: tuple[float, float] = (0.0, 0.0)
    ) -> tuple[np.ndarray, np.ndarray]:
        """Downward rays through continuous global pixels ``(gpx, gpy)``."""
        return _down_rays(self.frame, gpx, gpy, self.zoom, self.scale, self.z_top, shift)


def render_satellite(
    town: Town,
    frame: LocalFrame,
    cfg: SatelliteConfig | None = None,
    rng: np.random.Generator | None = None,
    truth_caster: SceneCaster | None = None,
) -> SatMosaic:
    """Render the town's satellite mosaic and its truth rasters (see the module docstring).

    ``rng`` drives the sensor noise (default: ``default_rng(cfg.seed)``); ``truth_caster`` may
    pass a ready ``SceneCaster(town)`` (the drive's world) to save building it again.
    """
    cfg = cfg or SatelliteConfig()
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    zoom, scale = int(cfg.zoom), int(cfg.scale)
    px0, py0, width, height = mosaic_bounds(town, frame, zoom, scale)
    z_lo, z_top = _scene_z_range(town)
    view = _View(frame, px0, py0, width, height, zoom, scale, z_top, z_top - z_lo)
    if truth_caster is None:
        truth_caster = SceneCaster(town)  # the drive's world: parked cars
    sat_caster = SceneCaster(town, include_parked_cars=False, cars=town.satellite_cars)
    class_id, alt_m = _truth_rasters(truth_caster, view, int(cfg.chunk_px))
    _stamp_thin_objects(town, frame, class_id, alt_m, px0, py0, zoom, scale)
    linear = _radiance(sat_caster, town, view, cfg)
    img8 = _sensor_image(linear, cfg, rng, width, height)
    return SatMosaic(
        image=np.ascontiguousarray(img8),
        class_id=class_id,
        alt_m=alt_m,
        px0=px0,
        py0=py0,
        zoom=zoom,
        scale=scale,
    )


def _truth_rasters(caster: SceneCaster, view: _View, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Class and top-surface altitude of each mosaic pixel, from one ray through its centre."""
    class_id = np.zeros((view.height, view.width), np.uint8)
    alt_m = np.full((view.height, view.width), np.nan, np.float32)
    for r, c, h, w in _chunks(view.height, view.width, step):
        gy, gx = np.mgrid[r : r + h, c : c + w]
        hits = caster.cast(
            *view.rays(gx + view.px0 + 0.5, gy + view.py0 + 0.5), view.max_range, None
        )
        ok = np.isfinite(hits.t)
        cls = np.where(ok, hits.class_id, CLASSES["void"]).astype(np.uint8)
        alt = np.where(ok, hits.xyz[:, 2] + view.frame.alt0, np.nan).astype(np.float32)
        class_id[r : r + h, c : c + w] = cls.reshape(h, w)
        alt_m[r : r + h, c : c + w] = alt.reshape(h, w)
    return class_id, alt_m


def _radiance(caster: SceneCaster, town: Town, view: _View, cfg: SatelliteConfig) -> np.ndarray:
    """Linear radiance of the satellite's world, one ray per output pixel (full_res_render,
    then area-downsampled to the effective resolution and back by ``_sensor_image``), or one
    per effective pixel (sx, sy output px apart)."""
    height, width = view.height, view.width
    f = max(float(cfg.effective_res_factor), 1.0)
    if cfg.full_res_render or f <= 1.0:
        rh, rw, sy, sx = height, width, 1.0, 1.0
    else:
        rh, rw = max(int(round(height / f)), 1), max(int(round(width / f)), 1)
        sy, sx = height / rh, width / rw
    linear = np.empty((rh, rw, 3), np.float32)
    sun = cfg.sun_dir_enu
    for r, c, h, w in _chunks(rh, rw, int(cfg.chunk_px)):
        gy, gx = np.mgrid[r : r + h, c : c + w].astype(np.float64)
        # sample centres on the render grid, in output-pixel units (exact for step 1)
        cpx = view.px0 + (gx + 0.5) * sx
        cpy = view.py0 + (gy + 0.5) * sy
        origins, dirs = view.rays(cpx, cpy, cfg.misregistration_m)
        hits = caster.cast(origins, dirs, view.max_range, None)
        linear[r : r + h, c : c + w] = _shade(caster, hits, town, sun, cfg).reshape(h, w, 3)
        del hits, origins, dirs
    return linear


def _sensor_image(
    linear: np.ndarray, cfg: SatelliteConfig, rng: np.random.Generator, width: int, height: int
) -> np.ndarray:
    """The domain gap: colour grading, lower effective resolution, blur, sensor noise (from
    ``rng``) and JPEG artefacts; (height, width, 3) uint8 RGB."""
    f = max(float(cfg.effective_res_factor), 1.0)
    disp = _grade(linear, cfg)
    del linear
    if disp.shape[:2] != (height, width):
        disp = cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR)
    elif f > 1.0:
        small = cv2.resize(
            disp,
            (max(int(round(width / f)), 1), max(int(round(height / f)), 1)),
            interpolation=cv2.INTER_AREA,
        )
        disp = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
        del small
    if cfg.blur_sigma_px > 0:
        disp = cv2.GaussianBlur(disp, (0, 0), cfg.blur_sigma_px)
    if cfg.noise_sigma > 0:
        disp += rng.standard_normal(disp.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
    img8 = np.clip(disp * 255.0 + 0.5, 0, 255).astype(np.uint8)
    del disp
    if cfg.jpeg_quality < 100:
        ok, buf = cv2.imencode(
            ".jpg", img8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)]
        )
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        img8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return img8


def _stamp(
    class_id: np.ndarray, alt_m: np.ndarray, r: np.ndarray, c: np.ndarray, top: np.ndarray, cls
) -> None:
    """Raise pixels (r, c) to altitude ``top`` with class ``cls`` where that is higher."""
    h, w = class_id.shape
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    r, c, top = r[ok], c[ok], top[ok]
    cls = np.broadcast_to(np.asarray(cls, np.uint8), ok.shape)[ok]
    if len(r) == 0:
        return
    idx = r * w + c
    order = np.lexsort((-top, idx))  # per pixel, highest first
    first = np.r_[True, idx[order][1:] != idx[order][:-1]]
    sel = order[first]
    cur = alt_m.reshape(-1)[idx[sel]]
    up = ~(cur >= top[sel])  # NaN (nothing there) counts as lower
    alt_m.reshape(-1)[idx[sel][up]] = top[sel][up]
    class_id.reshape(-1)[idx[sel][up]] = cls[sel][up]


def _stamp_thin_objects(
    town: Town,
    frame: LocalFrame,
    class_id: np.ndarray,
    alt_m: np.ndarray,
    px0: int,
    py0: int,
    zoom: int,
    scale: int,
    step_m: float = 0.01,
) -> None:
    """Write poles and sign plates into every truth pixel they touch.

    They are thinner than a pixel, so rays through pixel centres can miss them; the truth's
    top surface must never lie below an object. The geometry follows ``scene.py`` (pole:
    vertical cylinder of ``height_m`` above the terrain; sign: ``SIGN_THICKNESS_M`` x
    ``SIGN_SIZE_M`` plate beside the pole top, normal along ``sign_yaw``, top 5 cm below it).
    """
    po = town.poles
    xy = np.asarray(po.xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return
    g = np.asarray(town.terrain.height(xy[:, 0], xy[:, 1]), np.float64).reshape(-1)
    radius = np.asarray(po.radius_m, np.float64).reshape(-1)
    height = np.asarray(po.height_m, np.float64).reshape(-1)
    sign = np.asarray(po.sign, bool).reshape(-1)
    yaw = np.asarray(po.sign_yaw, np.float64).reshape(-1)
    pts, tops, classes = [], [], []
    for k in range(len(xy)):
        n = int(np.ceil(radius[k] / step_m))
        o = np.arange(-n, n + 1) * step_m
        ox, oy = np.meshgrid(o, o)
        inside = ox**2 + oy**2 <= radius[k] ** 2
        p = np.c_[ox[inside], oy[inside]] + xy[k]
        pts.append(p)
        tops.append(np.full(len(p), g[k] + height[k]))
        classes.append(np.full(len(p), CLASSES["pole"], np.uint8))
        if sign[k]:
            nrm = np.array([math.cos(yaw[k]), math.sin(yaw[k])])
            across = np.array([-nrm[1], nrm[0]])
            centre = xy[k] + nrm * (radius[k] + SIGN_THICKNESS_M)
            a = np.linspace(-SIGN_THICKNESS_M / 2, SIGN_THICKNESS_M / 2, 3)
            b = np.linspace(-SIGN_SIZE_M / 2, SIGN_SIZE_M / 2, int(SIGN_SIZE_M / step_m) + 1)
            aa, bb = np.meshgrid(a, b)
            p = centre + aa.reshape(-1, 1) * nrm + bb.reshape(-1, 1) * across
            pts.append(p)
            tops.append(np.full(len(p), g[k] + height[k] - 0.05))
            classes.append(np.full(len(p), CLASSES["sign"], np.uint8))
    p = np.concatenate(pts)
    px, py = frame.to_pixel(p, zoom, scale)
    c = np.floor(px).astype(np.int64) - px0
    r = np.floor(py).astype(np.int64) - py0
    top = (np.concatenate(tops) + frame.alt0).astype(np.float32)
    _stamp(class_id, alt_m, r, c, top, np.concatenate(classes))


def _shade(
    caster: SceneCaster, hits: Hits, town: Town, sun: np.ndarray, cfg: SatelliteConfig
) -> np.ndarray:
    """Linear radiance (M, 3) of downward hits: albedo x (ambient + direct sun unless shadowed)."""
    n = len(hits.t)
    out = np.full((n, 3), VOID_GREY, np.float32)
    idx = np.flatnonzero(np.isfinite(hits.t))
    if len(idx) == 0:
        return out
    sub = hits.take(idx)
    alb = np.asarray(albedo(sub, town, SATELLITE_APPEARANCE), np.float32).reshape(-1, 3)
    normal = np.asarray(sub.normal, np.float64)
    direct = np.clip((normal @ sun) / max(sun[2], 1e-3), 0.0, 1.3)
    li = np.flatnonzero(direct > 0)
    if len(li):
        o = np.asarray(sub.xyz, np.float64)[li] + 0.03 * normal[li] + 0.01 * sun
        d = np.broadcast_to(sun, o.shape)
        direct[li[caster.occluded(o, d, 500.0)]] = 0.0
    shade = cfg.ambient + (1.0 - cfg.ambient) * direct
    out[idx] = alb * shade[:, None].astype(np.float32)
    return out
