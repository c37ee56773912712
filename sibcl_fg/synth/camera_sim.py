"""Camera simulator: one primary ray per pixel through the shared `SceneCaster`.

Shading: Lambertian sun light with cast shadows (shadow rays from each lit hit towards the
sun) plus a sky ambient term, aerial haze with distance, a sky gradient with a sun glow and
clouds, vignetting, exposure, sensor noise (shot + read) and gamma 2.2.
"""

from __future__ import annotations

import numpy as np

from sibcl_fg.synth.materials import CAMERA_APPEARANCE, Appearance, albedo, fbm
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.world import Cars, Town

SUN_RGB = np.array([1.0, 0.96, 0.88], np.float32)  # direct sun irradiance (relative)
AMBIENT_RGB = np.array([0.30, 0.34, 0.42], np.float32)  # sky light on an upward surface
HAZE_RGB = np.array([0.62, 0.68, 0.75], np.float32)
HAZE_DIST_M = 4000.0  # m, e-folding distance of the aerial haze (clear day)
SKY_ZENITH = np.array([0.18, 0.32, 0.70], np.float32)
SKY_HORIZON = np.array([0.62, 0.70, 0.80], np.float32)
SHADOW_RANGE_M = 200.0  # m, how far shadow rays look for an occluder
SHADOW_OFFSET_M = 0.02  # m, shadow ray start offset (along the normal and towards the sun)
READ_NOISE = 0.004  # linear units
SHOT_NOISE = 0.0004  # variance per linear unit


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _camera_frame_rays(K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the camera frame (h*w, 3) and their z, cached per (K, size)."""
    key = (np.asarray(K, np.float64).tobytes(), int(size[0]), int(size[1]))
    if key not in _RAY_CACHE:
        w, h = size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel(), np.ones(w * h)], 1)
        d = pix @ np.linalg.inv(np.asarray(K, np.float64)).T  # pixel centre (0, 0) at uv (0, 0)
        d /= np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = (d, d[:, 2].copy())
    return _RAY_CACHE[key]


def camera_rays(
    T_cam2enu: np.ndarray, K: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ray directions in ENU (h*w, 3) (row-major pixels), the camera origin (3,), and the
    camera-frame z of each unit direction (h*w,) (depth = t * z_of_unit_dir)."""
    d_cam, z = _camera_frame_rays(K, size)
    R = np.asarray(T_cam2enu, np.float64)[:3, :3]
    d_enu = d_cam[:, 0:1] * R[:, 0] + d_cam[:, 1:2] * R[:, 1] + d_cam[:, 2:3] * R[:, 2]
    return d_enu, np.asarray(T_cam2enu, np.float64)[:3, 3].copy(), z


def sky_colour(dirs: np.ndarray, sun_dir: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Linear sky radiance (n, 3) for unit directions: gradient, sun glow, clouds."""
    e = dirs[:, 2].astype(np.float32)
    t = np.sqrt(np.clip(e, 0, 1))[:, None]
    sky = SKY_HORIZON * (1 - t) + SKY_ZENITH * t
    below = e < 0  # below the horizon beyond the town: hazy ground
    sky[below] = HAZE_RGB * 0.8
    cos_sun = np.clip(dirs @ sun_dir, 0, 1).astype(np.float32)
    sky += (0.25 * cos_sun**8 + 2.0 * cos_sun**600)[:, None] * SUN_RGB
    up = np.flatnonzero(e > 0.01)
    if len(up):
        k = 1500.0 / e[up]  # clouds on a plane 1.5 km above the camera
        cx = origin[0] + dirs[up, 0] * k
        cy = origin[1] + dirs[up, 1] * k
        c = fbm(cx, cy, 1500.0, 3, seed=991)
        cover = np.clip((c - 0.55) * 3.5, 0, 1) * np.clip(e[up] * 8, 0, 1)
        cloud = np.float32(0.85) * (0.9 + 0.2 * fbm(cx, cy, 200.0, 2, seed=992))
        sky[up] = sky[up] * (1 - cover[:, None]) + cloud[:, None] * cover[:, None]
    return sky


def render_camera(
    caster: SceneCaster,
    town: Town,
    T_cam2enu: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int] = (1242, 375),
    sun_dir_enu: np.ndarray = (0.4, -0.5, 0.77),
    exposure: float = 1.0,
    rng: np.random.Generator | None = None,
    dynamic: Cars | None = None,
    appearance: Appearance = CAMERA_APPEARANCE,
    max_range: float = 300.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera image.

    `T_cam2enu` is the camera pose (camera axes x right, y down, z forward), `K` the 3x3
    intrinsics with the pixel-centre convention of `geometry/camera.py` (pixel (0, 0) centre at
    uv (0, 0)), `size` (w, h) px, `sun_dir_enu` the direction towards the sun, `exposure` a
    linear gain (1 = nominal), `rng` the sensor-noise generator (None: no noise), `dynamic`
    the moving cars at this instant.

    Returns `image` (h, w, 3) uint8 RGB and `depth_m` (h, w) float32: the camera-frame z of the
    hit (depth along the optical axis, NOT the ray length), inf for sky and beyond `max_range`.
    """
    w, h = size
    dirs, origin, z_unit = camera_rays(T_cam2enu, K, size)
    hits = caster.cast(origin[None], dirs, max_range=max_range, dynamic=dynamic)
    sun = np.asarray(sun_dir_enu, np.float64)
    sun = sun / np.linalg.norm(sun)
    n = w * h
    rad = np.empty((n, 3), np.float32)
    hit = np.flatnonzero(hits.hit)
    miss = np.flatnonzero(~hits.hit)
    if len(miss):
        rad[miss] = sky_colour(dirs[miss], sun, origin)
    if len(hit):
        hs = hits.take(hit)
        alb = albedo(hs, town, appearance)
        nrm = hs.normal
        cos = (nrm.astype(np.float64) @ sun).astype(np.float32)
        lit = cos > 0
        li = np.flatnonzero(lit)
        if len(li) and sun[2] > 0:
            o = hs.xyz[li] + SHADOW_OFFSET_M * (nrm[li].astype(np.float64) + sun)
            occ = caster.occluded(o, np.broadcast_to(sun, o.shape), SHADOW_RANGE_M, dynamic)
            lit[li[occ]] = False
        direct = (
            np.where(lit, np.clip(cos, 0, 1), 0)[:, None]
            * SUN_RGB
            * np.float32(max(sun[2], 0) ** 0.3)
        )
        ambient = AMBIENT_RGB * (0.65 + 0.35 * nrm[:, 2:3])
        col = alb * (direct + ambient)
        fog = np.exp(-hs.t / np.float32(HAZE_DIST_M))[:, None]
        rad[hit] = col * fog + HAZE_RGB * (1 - fog)
    img = rad.reshape(h, w, 3)
    # vignetting, exposure, noise, gamma
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 * 0.5 + ((yy - h / 2) / (w / 2)) ** 2 * 0.5
    img = img * (1 - 0.18 * r2)[..., None] * np.float32(exposure)
    if rng is not None:
        sigma = np.sqrt(READ_NOISE**2 + SHOT_NOISE * np.clip(img, 0, None))
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    img = np.clip(img, 0, 1) ** np.float32(1 / 2.2)
    image = np.round(img * 255).astype(np.uint8)
    depth = np.full(n, np.inf, np.float32)
    depth[hit] = (hits.t[hit] * z_unit[hit]).astype(np.float32)
    return image, depth.reshape(h, w)
