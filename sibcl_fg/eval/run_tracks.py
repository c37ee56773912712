"""The methods of saved ``sibcl-fg smooth`` runs as tracks, and their plots.

A :class:`Track` is one method's per-frame positions and errors, read from a run's
``frames.csv`` (:func:`track_of`); :func:`demo_tracks` / :func:`run_tracks` pick the tracks of
a demo folder or of one run. :func:`plot_runs` draws ``trajectories.png`` (over the satellite
mosaic of the run's tiles, :func:`satellite_mosaic`), ``drift.png`` and ``error_cdfs.png``;
:func:`redraw_frame_figures` redraws the per-frame figures from their saved data. The runs
themselves are loaded by :mod:`sibcl_fg.eval.runs`, which re-exports these names.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sibcl_fg.eval.trajectory import position_errors

if TYPE_CHECKING:
    from sibcl_fg.eval.runs import Run

log = logging.getLogger(__name__)

METHODS: dict[str, str] = {
    "prior": "noisy prior",
    "odometry": "KISS-ICP only",
    "single": "single-frame SIBCL",
    "online": "fused online",
    "offline": "fused offline",
    "fixes": "SIBCL fixes",
}
"""Display names of the methods."""


# --------------------------------------------------------------------------- tracks
@dataclass
class Track:
    """One method's per-frame positions and errors."""

    name: str
    east_north_m: np.ndarray  # (N, 2)
    dist_m: np.ndarray  # (N,) distance travelled by the truth
    errors: dict[str, np.ndarray]  # "lateral", "longitudinal" (m), "yaw" (deg), signed
    position_error_m: np.ndarray  # (N,)
    cov_en_m2: np.ndarray | None = None  # (N, 2, 2) position covariance of the estimate
    dots: bool = False  # per-frame independent values: drawn as dots on the map


def track_of(run: Run, which: str, name: str, dots: bool = False, cov: bool = False) -> Track:
    """A track from a run's frames.csv: ``which`` = ``est``, ``prior``, ``fix`` or ``online``
    (the online pass of an offline run)."""
    c = run.frames
    pre = {"est": "", "prior": "prior_", "fix": "fix_", "online": "online_"}[which]
    xy = np.stack([c[f"{which}_east_m"], c[f"{which}_north_m"]], -1)
    gt = np.stack([c["gt_east_m"], c["gt_north_m"]], -1)
    cov_en = None
    if cov:
        cov_en = np.stack([
            np.stack([c["cov_ee"], c["cov_en"]], -1),
            np.stack([c["cov_en"], c["cov_nn"]], -1),
        ], -2)  # fmt: skip
    return Track(
        name=name,
        east_north_m=xy,
        dist_m=np.asarray(c["dist_m"], np.float64),
        errors={
            "lateral": c[f"{pre}err_lateral_m"],
            "longitudinal": c[f"{pre}err_longitudinal_m"],
            "yaw": c[f"{pre}err_yaw_deg"],
        },
        position_error_m=position_errors(gt, xy),
        cov_en_m2=cov_en,
        dots=dots,
    )


def truth_of(run: Run) -> np.ndarray:
    """(N, 2) true (east, north) m of a run."""
    return np.stack([run.frames["gt_east_m"], run.frames["gt_north_m"]], -1)


def demo_tracks(runs: Mapping[str, Run]) -> list[Track]:
    """noisy prior and single-frame SIBCL (dots), KISS-ICP only, fused offline (with its
    covariances), for the runs that exist."""
    tracks = []
    if "single" in runs:
        tracks.append(track_of(runs["single"], "prior", METHODS["prior"], dots=True))
    if "odometry" in runs:
        tracks.append(track_of(runs["odometry"], "est", METHODS["odometry"]))
    if "single" in runs:
        tracks.append(track_of(runs["single"], "est", METHODS["single"], dots=True))
    if "offline" in runs:
        off = runs["offline"]
        if "online_east_m" in off.frames and np.isfinite(off.frames["online_east_m"]).any():
            tracks.append(track_of(off, "online", METHODS["online"]))
        tracks.append(track_of(off, "est", METHODS["offline"], cov=True))
    return tracks


def run_tracks(run: Run) -> list[Track]:
    """The tracks of one smooth run: its sampled prior (mode single) or its fixes (modes with
    fusion), then its estimate (with covariances for online / offline)."""
    mode = run.mode
    tracks = []
    if mode == "single":
        tracks.append(track_of(run, "prior", METHODS["prior"], dots=True))
    elif mode in ("online", "offline") and np.isfinite(run.frames["fix_east_m"]).any():
        tracks.append(track_of(run, "fix", METHODS["fixes"], dots=True))
    tracks.append(track_of(run, "est", METHODS.get(mode, mode), dots=mode == "single",
                           cov=mode in ("online", "offline")))  # fmt: skip
    return tracks


# --------------------------------------------------------------------------- satellite
def satellite_mosaic(
    run: Run,
    east_north_m: np.ndarray,
    margin_m: float = 40.0,
    max_px: int = 2000,
) -> tuple[np.ndarray, tuple[float, float, float, float]] | None:
    """The satellite tiles of the run (``config.yaml``: ``root``/``sat_tiles``, zoom, scale)
    under the bounding box of ``east_north_m`` plus ``margin_m``, as ``(image, extent)``
    with ``extent = (east_min, east_max, north_min, north_max)`` m in the run's local frame;
    subsampled to at most ``max_px`` per side. None (with a warning) without tiles."""
    from sibcl_fg.data.oxts import DataError
    from sibcl_fg.data.satmap import XyzTileMap
    from sibcl_fg.geometry.geodesy import LocalFrame

    cfg, lf = run.config, run.summary.get("local_frame") or {}
    pts = np.asarray(east_north_m, np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not pts.size or not {"lat0", "lon0"} <= set(lf):
        return None
    zoom, scale = int(cfg.get("sat_zoom", 18)), int(cfg.get("sat_scale", 2))
    tiles_root = Path(str(cfg.get("root", "."))) / str(cfg.get("sat_tiles", "tiles"))
    frame = LocalFrame(lf["lat0"], lf["lon0"], lf.get("alt0", 0.0), lf.get("scale"))
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    px, py = frame.to_pixel(np.array([[lo[0], hi[1]], [hi[0], lo[1]]]), zoom, scale)
    gx0, gy0 = math.floor(float(px[0])), math.floor(float(py[0]))
    w, h = math.ceil(float(px[1])) - gx0, math.ceil(float(py[1])) - gy0
    step = max(1, math.ceil(max(w, h) / max_px))
    if w * h > 64e6:
        log.warning("satellite mosaic %d x %d px is too large: drawing without it", w, h)
        return None
    try:
        img = XyzTileMap(tiles_root, zoom, scale).read_window(gx0, gy0, w, h, fill_missing=True)
    except (DataError, OSError) as err:
        log.warning("no satellite mosaic under the trajectories (%s)", err)
        return None
    img = img[::step, ::step]
    e0, n1 = frame.from_pixel(gx0, gy0, zoom, scale)
    e1, n0 = frame.from_pixel(gx0 + img.shape[1] * step, gy0 + img.shape[0] * step, zoom, scale)
    return img, (float(e0), float(e1), float(n0), float(n1))


# --------------------------------------------------------------------------- plots
def plot_tracks_map(
    out_path: str | Path,
    truth_east_north_m: np.ndarray,
    tracks: Sequence[Track],
    mosaic: tuple[np.ndarray, tuple[float, float, float, float]] | None = None,
    title: str = "",
    dpi: float = 110,
) -> Path:
    """Truth and tracks over the satellite mosaic, with the 2-sigma position ellipses of the
    tracks that have covariances (about 30 per track)."""
    from sibcl_fg.eval.plots import plot_trajectories

    trajectories = {"truth": truth_east_north_m, **{t.name: t.east_north_m for t in tracks}}
    ellipses = {t.name: t.cov_en_m2 for t in tracks if t.cov_en_m2 is not None}
    n = max(len(truth_east_north_m), 1)
    img, extent = mosaic if mosaic is not None else (None, None)
    return plot_trajectories(
        out_path,
        trajectories,
        mosaic=img,
        mosaic_extent_m=extent,
        ellipses=ellipses,
        ellipse_every=max(1, n // 30),
        title=title,
        dpi=dpi,
        markers=[t.name for t in tracks if t.dots],
    )


def plot_tracks_drift(
    out_path: str | Path, tracks: Sequence[Track], title: str = "", dpi: float = 110
) -> Path:
    """Position error against distance travelled, one line per track (logarithmic error
    axis when the methods differ by more than 20x)."""
    from sibcl_fg.eval.plots import plot_error_vs_distance

    finite = [t.position_error_m[np.isfinite(t.position_error_m)] for t in tracks]
    meds = [float(np.median(e)) for e in finite if e.size and np.median(e) > 0]
    log_y = bool(meds) and max(meds) / min(meds) > 20.0
    errors = {t.name: (t.dist_m, t.position_error_m) for t in tracks}
    return plot_error_vs_distance(out_path, np.zeros(0), errors, title=title, log_y=log_y, dpi=dpi)


def plot_tracks_cdfs(
    out_path: str | Path, tracks: Sequence[Track], title: str = "", dpi: float = 110
) -> Path:
    """CDFs of |lateral|, |longitudinal| and |yaw| errors per track."""
    from sibcl_fg.eval.plots import plot_error_cdfs

    return plot_error_cdfs(out_path, {t.name: t.errors for t in tracks}, title=title, dpi=dpi)


def plot_runs(
    truth_run: Run, tracks: Sequence[Track], plots_dir: str | Path, title: str, dpi: float = 110
) -> list[Path]:
    """``trajectories.png``, ``drift.png`` and ``error_cdfs.png`` into ``plots_dir``."""
    plots_dir = Path(plots_dir)
    truth = truth_of(truth_run)
    all_xy = np.concatenate([truth, *(t.east_north_m for t in tracks)])
    # the mosaic covers the truth and what stays near it (a diverged track is not worth a
    # giant image); the view is still every track's bounding box
    finite = all_xy[np.all(np.isfinite(all_xy), axis=1)]
    lo, hi = truth.min(0) - 200.0, truth.max(0) + 200.0
    near = finite[np.all((finite >= lo) & (finite <= hi), axis=1)]
    mosaic = satellite_mosaic(truth_run, near)
    return [
        plot_tracks_map(
            plots_dir / "trajectories.png",
            truth,
            tracks,
            mosaic,
            title=f"{title}: trajectories",
            dpi=dpi,
        ),  # fmt: skip
        plot_tracks_drift(plots_dir / "drift.png", tracks, title=f"{title}: drift", dpi=dpi),
        plot_tracks_cdfs(plots_dir / "error_cdfs.png", tracks, title=f"{title}: errors", dpi=dpi),
    ]


def redraw_frame_figures(plots_dir: str | Path, dpi: float = 110) -> list[Path]:
    """Redraw the per-frame figures from every ``frame_*.npz`` in ``plots_dir``."""
    from sibcl_fg.eval.frame_figures import draw_frame_figures, load_frame_data

    out: list[Path] = []
    for npz in sorted(Path(plots_dir).glob("frame_*.npz")):
        out += draw_frame_figures(load_frame_data(npz), plots_dir, npz.stem, dpi=dpi)
    return out


__all__ = [
    "METHODS",
    "Track",
    "demo_tracks",
    "plot_runs",
    "plot_tracks_cdfs",
    "plot_tracks_drift",
    "plot_tracks_map",
    "redraw_frame_figures",
    "run_tracks",
    "satellite_mosaic",
    "track_of",
    "truth_of",
]
