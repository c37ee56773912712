"""Figures of the localizer: trajectories on the satellite mosaic, drift, error CDFs, the
paper's frame-alignment (Fig. 4/5) and attention (Fig. 3) figures.

Every function takes an ``out_path``, renders a PNG with a standalone
:class:`matplotlib.figure.Figure` (Agg, no pyplot state, so it is safe in threads and never
opens a window), writes it atomically and returns the path.

Conventions: map positions are (east, north) in metres of the local ENU frame; a north-up
satellite mosaic covers ``mosaic_extent_m = (east_min, east_max, north_min, north_max)``
(its first row is north). Image points are pixel coordinates (u right, v down) whose (0, 0) is
the centre of the top-left pixel. Headings are radians, 0 = east, counter-clockwise.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from sibcl_fg.eval.metrics import POSITION_THRESHOLDS_M, YAW_THRESHOLDS_DEG
from sibcl_fg.io import atomic_write_bytes

log = logging.getLogger(__name__)

TRUTH_NAMES: frozenset[str] = frozenset({"truth", "gt", "ground truth", "ground_truth", "true"})
"""Trajectory names drawn as the ground truth (black), case-insensitive."""

# tab10 without its grey, so no method is confused with the black truth
_PALETTE: tuple[str, ...] = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#bcbd22",
    "#17becf",
)
_POSE_COLOURS: dict[str, str] = {
    "initial": "red",
    "init": "red",
    "true": "lime",
    "truth": "lime",
    "gt": "lime",
    "estimated": "deepskyblue",
    "estimate": "deepskyblue",
    "est": "deepskyblue",
    "predicted": "deepskyblue",
}


def _colours(names: list[str]) -> dict[str, str]:
    """Black for the truth, palette colours in order for the rest."""
    out, k = {}, 0
    for name in names:
        if name.lower() in TRUTH_NAMES:
            out[name] = "black"
        else:
            out[name] = _PALETTE[k % len(_PALETTE)]
            k += 1
    return out


def _save(fig: Figure, out_path: str | Path, dpi: float) -> Path:
    """Render to PNG in memory, then write atomically (a reader never sees half a file)."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        fig.clear()  # free the artists now; a standalone Figure is not in pyplot's registry
    path = atomic_write_bytes(out_path, buf.getvalue())
    log.debug("wrote %s", path)
    return path


def _image(a: Any, what: str) -> np.ndarray:
    img = np.asarray(a)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(f"{what} must be (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    return img


def _xy(a: Any, what: str) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"{what} must be (N, 2), got {p.shape}")
    return p[:, :2]


def _ellipse_polygons(
    centres: np.ndarray, cov: np.ndarray, nsigma: float, n_vertices: int = 48
) -> np.ndarray:
    """Closed outlines (K, n_vertices, 2) of the ``nsigma`` ellipses of 2x2 covariances."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    radii = nsigma * np.sqrt(np.clip(vals, 0.0, None))  # (K, 2) along the eigenvectors
    ang = np.linspace(0.0, 2.0 * np.pi, n_vertices)
    circle = np.stack([np.cos(ang), np.sin(ang)], -1)  # (M, 2)
    return centres[:, None, :] + np.einsum("kij,kj,mj->kmi", vecs, radii, circle)


def _draw_mosaic(
    ax: Any, mosaic: np.ndarray, mosaic_extent_m: tuple[float, float, float, float] | None
) -> None:
    """The north-up satellite mosaic under the trajectories."""
    if mosaic_extent_m is None:
        raise ValueError("mosaic given without mosaic_extent_m")
    e0, e1, n0, n1 = (float(v) for v in mosaic_extent_m)
    # origin "upper" + extent (left, right, bottom, top): row 0 is the northern edge
    img = _image(mosaic, "mosaic")
    ax.imshow(
        img,
        extent=(e0, e1, n0, n1),
        origin="upper",
        interpolation="bilinear",
        cmap="gray" if img.ndim == 2 else None,
        zorder=0,
    )


def _draw_tracks(
    ax: Any, tracks: Mapping[str, np.ndarray], colours: Mapping[str, str], dots: Collection[str]
) -> None:
    """Each track as a line (the truth thicker, below the others) or, in ``dots``, as dots."""
    for name, xy in tracks.items():
        truth = colours[name] == "black"
        if name in dots:
            ax.scatter(xy[:, 0], xy[:, 1], s=12.0, color=colours[name], edgecolors="white",
                       linewidths=0.3, alpha=0.85, label=name, zorder=4)  # fmt: skip
            continue
        ax.plot(
            xy[:, 0],
            xy[:, 1],
            color=colours[name],
            lw=2.0 if truth else 1.4,
            label=name,
            zorder=3 if truth else 4,
        )


def _draw_ellipses(
    ax: Any,
    name: str,
    xy: np.ndarray,
    cov: np.ndarray,
    colour: str,
    every: int,
    nsigma: float,
) -> None:
    """The ``nsigma`` position ellipses (N, 2, 2 covariances, m^2) of every ``every``-th
    frame of one track (frames with non-finite values skipped)."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (len(xy), 2, 2):
        raise ValueError(f"ellipses {name!r}: expected shape ({len(xy)}, 2, 2), got {cov.shape}")
    idx = np.arange(0, len(xy), max(1, int(every)))
    ok = np.all(np.isfinite(cov[idx]), axis=(1, 2)) & np.all(np.isfinite(xy[idx]), axis=1)
    idx = idx[ok]
    if idx.size:
        polys = _ellipse_polygons(xy[idx], cov[idx], nsigma)
        ax.add_collection(
            LineCollection(list(polys), colors=colour, linewidths=0.8, alpha=0.8, zorder=5)
        )


def _fit_view(fig: Figure, ax: Any, tracks: Mapping[str, np.ndarray], margin_m: float) -> None:
    """The view: the tracks' bounding box plus ``margin_m``, the figure shaped like it."""
    pts = np.concatenate(list(tracks.values()))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.size:
        lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        # figure shaped like the view (equal axes), so a long drive is not a thin strip
        aspect = float(np.clip((hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9), 0.3, 1.6))
        fig.set_size_inches(8.0, 1.2 + 6.8 * aspect)


# --------------------------------------------------------------------------- trajectories
def plot_trajectories(
    out_path: str | Path,
    trajectories: Mapping[str, np.ndarray],
    mosaic: np.ndarray | None = None,
    mosaic_extent_m: tuple[float, float, float, float] | None = None,
    ellipses: Mapping[str, np.ndarray] | None = None,
    ellipse_every: int = 10,
    ellipse_nsigma: float = 2.0,
    title: str = "",
    dpi: float = 120,
    margin_m: float = 20.0,
    markers: Collection[str] = (),
) -> Path:
    """Trajectories (name -> (N, 2) east/north m) over the satellite mosaic.

    The truth (a name in :data:`TRUTH_NAMES`) is black, the others get distinct colours.
    ``mosaic`` (H, W, 3) uint8, north up, is drawn under them at ``mosaic_extent_m``; the view
    is the trajectories' bounding box plus ``margin_m``. ``ellipses`` (name -> (N, 2, 2)
    position covariances, m^2, matched to that trajectory's frames) draws the
    ``ellipse_nsigma`` ellipse of every ``ellipse_every``-th frame. Names in ``markers`` are
    drawn as dots instead of a line (per-frame estimates that are not a path, e.g. priors
    sampled independently for every frame).
    """
    if not trajectories:
        raise ValueError("no trajectories to plot")
    tracks = {name: _xy(xy, f"trajectory {name!r}") for name, xy in trajectories.items()}
    colours = _colours(list(tracks))
    fig = Figure(figsize=(7.0, 7.0))
    ax = fig.add_subplot()
    if mosaic is not None:
        _draw_mosaic(ax, mosaic, mosaic_extent_m)
    else:
        ax.grid(True, alpha=0.3)
    _draw_tracks(ax, tracks, colours, set(markers))
    for name, cov in (ellipses or {}).items():
        if name not in tracks:
            raise ValueError(f"ellipses for {name!r}, which is not a trajectory")
        _draw_ellipses(ax, name, tracks[name], cov, colours[name], ellipse_every, ellipse_nsigma)
    _fit_view(fig, ax, tracks, margin_m)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize="small", framealpha=0.85)
    fig.tight_layout()
    return _save(fig, out_path, dpi)


def plot_error_vs_distance(
    out_path: str | Path,
    distance_m: np.ndarray,
    errors: Mapping[str, np.ndarray | tuple[np.ndarray, np.ndarray]],
    title: str = "",
    log_y: bool = False,
    dpi: float = 120,
) -> Path:
    """Drift analysis: position error (m) against distance driven (m), one line per method.

    ``errors`` maps a method to its errors (N,) at ``distance_m`` (N,), or to its own
    ``(distance_m, error_m)`` pair (methods matched on different frames). ``log_y``: logarithmic
    error axis (non-positive errors are left out there).
    """
    if not errors:
        raise ValueError("no errors to plot")
    dist = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    colours = _colours(list(errors))
    fig = Figure(figsize=(7.0, 4.0))
    ax = fig.add_subplot()
    for name, value in errors.items():
        if isinstance(value, tuple):
            d = np.asarray(value[0], dtype=np.float64).reshape(-1)
            e = np.asarray(value[1], dtype=np.float64).reshape(-1)
        else:
            d, e = dist, np.asarray(value, dtype=np.float64).reshape(-1)
        if d.shape != e.shape:
            raise ValueError(f"errors {name!r}: {e.size} values for {d.size} distances")
        if log_y:
            e = np.where(e > 0, e, np.nan)
        ax.plot(d, e, color=colours[name], lw=1.3, label=name)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel("distance travelled (m)")
    ax.set_ylabel("position error (m)")
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return _save(fig, out_path, dpi)


# --------------------------------------------------------------------------- error CDFs
_CDF_AXES: tuple[tuple[str, str, tuple[float, ...]], ...] = (
    ("lateral", "|lateral error| (m)", POSITION_THRESHOLDS_M),
    ("longitudinal", "|longitudinal error| (m)", POSITION_THRESHOLDS_M),
    ("yaw", "|yaw error| (deg)", YAW_THRESHOLDS_DEG),
)


def _axis_values(per_method: Mapping[str, Any], axis: str) -> np.ndarray | None:
    value = per_method.get(axis)
    if value is None and axis == "yaw":
        value = per_method.get("yaw_deg")  # the key of map_pose.pose_errors
    if value is None:
        return None
    return np.abs(np.asarray(value, dtype=np.float64).reshape(-1))


def plot_error_cdfs(
    out_path: str | Path,
    errors: Mapping[str, Mapping[str, np.ndarray]],
    title: str = "",
    dpi: float = 120,
) -> Path:
    """Cumulative distributions of |error| per method in three panels: lateral (m),
    longitudinal (m), yaw (deg), with the Table I recall thresholds as dotted lines.

    ``errors``: method -> ``{"lateral", "longitudinal", "yaw"}`` (``"yaw_deg"`` accepted)
    per-frame errors. A non-finite error counts as a failure: the curve ends below 100 %.
    """
    if not errors:
        raise ValueError("no errors to plot")
    colours = _colours(list(errors))
    fig = Figure(figsize=(12.0, 3.8))
    axes = fig.subplots(1, 3)
    for ax, (axis, label, thresholds) in zip(axes, _CDF_AXES, strict=True):
        x_max = 1.5 * max(thresholds)
        for name, per_method in errors.items():
            a = _axis_values(per_method, axis)
            if a is None or a.size == 0:
                continue
            finite = np.sort(a[np.isfinite(a)])
            recall_pct = 100.0 * np.arange(1, finite.size + 1) / a.size
            # start at (0, 0) so a curve is visible even for a single frame
            ax.step(
                np.r_[0.0, finite],
                np.r_[0.0, recall_pct],
                where="post",
                color=colours[name],
                lw=1.4,
                label=name,
            )
            if finite.size:
                x_max = max(x_max, float(np.percentile(finite, 95.0)))
        for t in thresholds:
            ax.axvline(t, color="0.4", ls=":", lw=1.0)
        ax.set_xlim(0.0, x_max)
        ax.set_ylim(0.0, 100.0)
        ax.set_xlabel(label)
        ax.set_ylabel("frames (%)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="lower right", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out_path, dpi)


# --------------------------------------------------------------------------- paper figures
def _draw_vehicle(
    ax: Any, name: str, uv: Any, yaw: float | None, colour: str, arrow_px: float
) -> None:
    """A vehicle position (2,) in crop pixels as a marker, with a heading arrow of
    ``arrow_px`` when its map heading ``yaw`` (rad, 0 = east, CCW) is given."""
    u, v = np.asarray(uv, dtype=np.float64).reshape(-1)[:2]
    ax.plot(
        u,
        v,
        marker="o",
        ms=7,
        mfc=colour,
        mec="black",
        mew=1.0,
        ls="none",
        label=f"{name} vehicle",
    )
    if yaw is not None:
        # north-up image: east = +u, north = -v
        du, dv = arrow_px * np.cos(yaw), -arrow_px * np.sin(yaw)
        ax.annotate(
            "",
            xy=(u + du, v + dv),
            xytext=(u, v),
            arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.5},
        )


def plot_frame_alignment(
    out_path: str | Path,
    sat_image: np.ndarray,
    uv_points: Mapping[str, np.ndarray],
    vehicle_uv: Mapping[str, np.ndarray],
    iterates_uv: np.ndarray | None = None,
    title: str = "",
    vehicle_yaw_rad: Mapping[str, float] | None = None,
    arrow_px: float | None = None,
    dpi: float = 120,
) -> Path:
    """The paper's Fig. 4/5: LiDAR points projected into the satellite crop for each pose.

    ``uv_points``: pose name (e.g. ``"initial"``, ``"true"``, ``"estimated"``) -> (N, 2) pixel
    coordinates drawn as small dots; ``vehicle_uv``: the same names -> (2,) vehicle position,
    drawn as a marker, with a heading arrow when ``vehicle_yaw_rad`` (map heading, 0 = east,
    CCW; the crop is north up) has that name; ``iterates_uv`` (T, 2): the vehicle position
    after each LM iterate, drawn as a path. Known names get the paper's colours (initial red,
    true green, estimated blue).
    """
    img = _image(sat_image, "sat_image")
    h, w = img.shape[:2]
    names = list(dict.fromkeys([*uv_points, *vehicle_uv]))
    palette = iter(_PALETTE)
    colours = {n: _POSE_COLOURS.get(n.lower()) or next(palette, "white") for n in names}
    fig = Figure(figsize=(6.0, 6.0))
    ax = fig.add_subplot()
    # extent so that integer coordinates are pixel centres: (0, 0) = centre of top-left pixel
    ax.imshow(
        img,
        extent=(-0.5, w - 0.5, h - 0.5, -0.5),
        interpolation="nearest",
        cmap="gray" if img.ndim == 2 else None,
    )
    for name, uv in uv_points.items():
        uv = _xy(uv, f"uv_points {name!r}")
        ax.scatter(
            uv[:, 0],
            uv[:, 1],
            s=4.0,
            c=colours[name],
            linewidths=0,
            alpha=0.9,
            label=f"{name} points",
        )
    if iterates_uv is not None:
        it = _xy(iterates_uv, "iterates_uv")
        ax.plot(it[:, 0], it[:, 1], "-o", color="yellow", ms=2.5, lw=1.0, label="LM iterates")
    arrow = arrow_px if arrow_px is not None else 0.06 * max(h, w)
    for name, uv in vehicle_uv.items():
        yaw = (vehicle_yaw_rad or {}).get(name)
        _draw_vehicle(ax, name, uv, yaw, colours[name], arrow)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    if names or iterates_uv is not None:
        ax.legend(loc="upper right", fontsize="x-small", markerscale=2.0, framealpha=0.8)
    fig.tight_layout()
    return _save(fig, out_path, dpi)


def _normalise(a: Any) -> np.ndarray:
    """Min-max to [0, 1] (NaN -> 0; a constant map -> 0)."""
    a = np.nan_to_num(np.asarray(a, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if a.ndim != 2:
        raise ValueError(f"attention must be (h, w), got {a.shape}")
    span = a.max() - a.min() if a.size else 0.0
    return (a - a.min()) / span if span > 0 else np.zeros_like(a)


def plot_attention(
    out_path: str | Path,
    ground_image: np.ndarray,
    ground_attention: np.ndarray,
    sat_image: np.ndarray,
    sat_attention: np.ndarray,
    title: str = "",
    cmap: str = "jet",
    alpha: float = 0.5,
    dpi: float = 120,
) -> Path:
    """The paper's Fig. 3: ground image and satellite crop (left) with their attention maps
    upsampled to the image size and overlaid (right), in a 2x2 grid. Attention maps (h, w) of
    any resolution are min-max normalised per map."""
    g_img, s_img = _image(ground_image, "ground_image"), _image(sat_image, "sat_image")
    g_att, s_att = _normalise(ground_attention), _normalise(sat_attention)
    gh, gw = g_img.shape[:2]
    sh, sw = s_img.shape[:2]
    fig = Figure(figsize=(10.0, 5.0 * (gh / gw + sh / sw)))
    # rows as tall as the images are at equal width, so neither row is squeezed
    axes = fig.subplots(2, 2, gridspec_kw={"height_ratios": [gh / gw, sh / sw]})
    for row, (img, att, name) in enumerate(((g_img, g_att, "ground"), (s_img, s_att, "satellite"))):
        h, w = img.shape[:2]
        extent = (-0.5, w - 0.5, h - 0.5, -0.5)
        gray = "gray" if img.ndim == 2 else None
        axes[row, 0].imshow(img, extent=extent, cmap=gray)
        axes[row, 0].set_title(f"{name} image", fontsize="small")
        axes[row, 1].imshow(img, extent=extent, cmap=gray)
        # the same extent stretches the coarse map over the image: bilinear upsampling
        axes[row, 1].imshow(
            att, extent=extent, cmap=cmap, alpha=alpha, vmin=0.0, vmax=1.0, interpolation="bilinear"
        )
        axes[row, 1].set_title(f"{name} attention", fontsize="small")
        for ax in axes[row]:
            ax.set_axis_off()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out_path, dpi)


__all__ = [
    "TRUTH_NAMES",
    "plot_attention",
    "plot_error_cdfs",
    "plot_error_vs_distance",
    "plot_frame_alignment",
    "plot_trajectories",
]
