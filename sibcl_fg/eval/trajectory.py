"""Drift metrics of estimated trajectories against the truth.

Poses are ``T_world_cam`` (N, 4, 4): the pose of the tracked frame (camera, IMU, ...) in a
world frame, translations in metres. The metrics never assume which world axes are
horizontal: positions are compared in all three dimensions (for a ground vehicle whose height
comes from the truth, this equals the horizontal error).

* association and alignment: :func:`associate` (nearest timestamps), :func:`align_umeyama`.
* metrics: :func:`distance_travelled`, :func:`position_errors`, :func:`ate` (absolute
  trajectory error), :func:`drift_line` and :func:`error_vs_distance` (drift: error growth
  with distance), :func:`rpe` (KITTI-style relative error over segments of a given length).
* :func:`compare` / :func:`drift_report`: the ``sibcl-fg drift`` command's JSON and table.

The trajectory files (KITTI / TUM) are read and written by
:mod:`sibcl_fg.eval.trajectory_files`; its functions are importable from here too.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.trajectory_files import (
    _as_poses,
    detect_format,
    quat_to_rotation,
    read_kitti,
    read_trajectory,
    read_tum,
    rotation_to_quat,
    write_kitti,
    write_tum,
)

log = logging.getLogger(__name__)

DRIFT_COLUMNS: tuple[str, ...] = (
    "estimate",
    "n",
    "ATE rmse m",
    "ATE median m",
    "t_rel %",
    "r_rel deg/100m",
    "slope m/100m",
)
"""Columns of the rows returned by :func:`drift_report`."""


# --------------------------------------------------------------------------- helpers
def _num(x: Any) -> float | None:
    """A JSON-safe number: finite floats stay, NaN / inf / None become None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _inv_poses(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi]; atan2 of sin and cos stays exact for tiny angles (arccos of
    a cosine near 1 would give ~1e-8 rad of noise)."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    return np.arctan2(0.5 * np.linalg.norm(axis, axis=-1), cos)


# --------------------------------------------------------------------------- association
def associate(
    t_gt: np.ndarray, t_est: np.ndarray, max_dt_s: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Pair each estimate with the nearest ground-truth timestamp within ``max_dt_s``.

    One-to-one (when two estimates pick the same ground-truth stamp, the closer one wins).
    Returns index arrays ``(idx_gt, idx_est)`` in increasing ground-truth time.
    """
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(-1)
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    empty = np.zeros(0, dtype=np.int64)
    if t_gt.size == 0 or t_est.size == 0:
        return empty, empty
    order = np.argsort(t_gt, kind="stable")
    ts = t_gt[order]
    right = np.clip(np.searchsorted(ts, t_est), 0, len(ts) - 1)
    left = np.clip(right - 1, 0, len(ts) - 1)
    take_left = np.abs(t_est - ts[left]) <= np.abs(t_est - ts[right])
    nearest = np.where(take_left, left, right)
    dt = np.abs(t_est - ts[nearest])
    est_idx = np.flatnonzero(dt <= max_dt_s)
    # one-to-one: sort candidates by |dt| and keep the first estimate per ground-truth stamp
    by_dt = est_idx[np.argsort(dt[est_idx], kind="stable")]
    _, first = np.unique(nearest[by_dt], return_index=True)
    est_idx = by_dt[first]
    gt_sorted_pos = nearest[est_idx]  # np.unique sorted these: increasing gt time
    return order[gt_sorted_pos].astype(np.int64), est_idx.astype(np.int64)


# --------------------------------------------------------------------------- alignment
def align_umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s * R @ src + t`` (Umeyama 1991) of point sets (N, d).

    Returns ``(R (d, d), t (d,), s)`` with ``s = 1`` unless ``with_scale``. Planar (or
    collinear) point sets are fine: the reflection fix keeps ``det(R) = +1``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise ValueError(f"src and dst must both be (N, d), got {src.shape} and {dst.shape}")
    n, d = src.shape
    if n < 2:
        raise ValueError(f"alignment needs at least 2 points, got {n}")
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    xs, xd = src - mu_src, dst - mu_dst
    cov = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1] = -1.0
    R = U @ np.diag(S) @ Vt
    s = 1.0
    if with_scale:
        var_src = np.mean(np.sum(xs**2, axis=1))
        if var_src <= 0:
            raise ValueError("cannot estimate a scale from coincident points")
        s = float(np.sum(D * S) / var_src)
    t = mu_dst - s * R @ mu_src
    return R, t, s


def apply_alignment(T_world_cam: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) moved by the rigid transform ``(R (3, 3), t (3,))``: ``[R|t] @ T``."""
    T = _as_poses(T_world_cam)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A @ T


# --------------------------------------------------------------------------- metrics
def distance_travelled(xy_or_xyz: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) in metres of positions (N, d), starting at 0."""
    p = np.asarray(xy_or_xyz, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"positions must be (N, d), got {p.shape}")
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _positions_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 2:
        raise ValueError(f"gt and est positions must both be (N, d), got {gt.shape}, {est.shape}")
    return gt, est


def position_errors(gt_xyz: np.ndarray, est_xyz: np.ndarray) -> np.ndarray:
    """Per-frame distance (N,) in m between matched positions (N, d) of the truth and an
    estimate."""
    gt, est = _positions_pair(gt_xyz, est_xyz)
    return np.linalg.norm(est - gt, axis=1)


def drift_line(distance_m: np.ndarray, error_m: np.ndarray) -> tuple[float | None, float | None]:
    """``(slope m per 100 m, intercept m)`` of the least-squares line ``error = a + b *
    distance`` (100 b: a constant offset is not drift); ``(None, None)`` for fewer than 2
    frames or no distance travelled."""
    dist = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    err = np.asarray(error_m, dtype=np.float64).reshape(-1)
    if dist.size < 2 or not np.ptp(dist) > 0:
        return None, None
    A = np.stack([np.ones_like(dist), dist], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, err, rcond=None)
    return 100.0 * float(b), float(a)


def ate(gt_xyz: np.ndarray, est_xyz: np.ndarray, align: bool = False) -> dict[str, float | None]:
    """Absolute trajectory error of positions (N, d): ``rmse_m``, ``mean_m``, ``median_m``,
    ``max_m``, ``p95_m`` of the per-frame distance. ``align``: first move the estimate by the
    rigid (no scale) Umeyama fit onto the truth."""
    gt, est = _positions_pair(gt_xyz, est_xyz)
    if align:
        R, t, _ = align_umeyama(est, gt)
        est = est @ R.T + t
    e = position_errors(gt, est)
    if e.size == 0:
        return dict.fromkeys(("rmse_m", "mean_m", "median_m", "max_m", "p95_m"))
    return {
        "rmse_m": _num(np.sqrt(np.mean(e**2))),
        "mean_m": _num(np.mean(e)),
        "median_m": _num(np.median(e)),
        "max_m": _num(np.max(e)),
        "p95_m": _num(np.percentile(e, 95.0)),
    }


def error_vs_distance(
    gt_xy: np.ndarray, est_xy: np.ndarray, bin_m: float = 100.0
) -> dict[str, Any]:
    """Drift analysis: how the position error grows with the distance driven.

    ``gt_xy``, ``est_xy``: matched positions (N, d) (d = 2 or 3), distance measured along the
    truth. Returns ``distance_m`` (N,), ``error_m`` (N,), ``slope_m_per_100m`` (least-squares
    line ``error = a + b * distance``, 100 b: a constant offset is not drift),
    ``intercept_m`` (a), ``length_m``, ``drift_percent`` (final error / length, in %) and
    ``binned``: per ``bin_m`` of distance ``{"from_m", "to_m", "n", "median_m"}`` (median None
    in an empty bin).
    """
    gt, est = _positions_pair(gt_xy, est_xy)
    if bin_m <= 0:
        raise ValueError(f"bin_m must be positive, got {bin_m}")
    dist = distance_travelled(gt)
    err = position_errors(gt, est)
    length = float(dist[-1]) if dist.size else 0.0
    slope, intercept = drift_line(dist, err)
    drift = 100.0 * float(err[-1]) / length if length > 0 else None
    n_bins = max(1, math.ceil(length / bin_m)) if dist.size else 0
    which = np.minimum((dist // bin_m).astype(np.int64), n_bins - 1)  # the end joins the last
    binned = []
    for k in range(n_bins):
        sel = err[which == k]
        binned.append(
            {
                "from_m": k * bin_m,
                "to_m": (k + 1) * bin_m,
                "n": int(sel.size),
                "median_m": _num(np.median(sel)) if sel.size else None,
            }
        )
    return {
        "distance_m": dist,
        "error_m": err,
        "slope_m_per_100m": _num(slope),
        "intercept_m": _num(intercept),
        "length_m": length,
        "drift_percent": _num(drift),
        "binned": binned,
    }


def rpe(
    gt: np.ndarray, est: np.ndarray, delta_m: float = 100.0, step: int = 1
) -> dict[str, float | int | None]:
    """KITTI-style relative pose error over segments of ``delta_m`` metres (of the truth).

    From every ``step``-th frame i, the segment ends at the first frame j whose travelled
    distance is at least ``delta_m`` further; the error is ``E = inv(est_i^-1 est_j) @
    (gt_i^-1 gt_j)`` (the KITTI devkit's). Returns ``t_rel_percent`` (mean |t(E)| / delta_m,
    in %), ``r_rel_deg_per_100m`` (mean angle(E) / delta_m, deg per 100 m) and
    ``n_segments`` (None values when the trajectory is shorter than ``delta_m``).
    """
    G, E = _as_poses(gt, "gt"), _as_poses(est, "est")
    if len(G) != len(E):
        raise ValueError(f"gt has {len(G)} poses, est {len(E)}")
    if delta_m <= 0:
        raise ValueError(f"delta_m must be positive, got {delta_m}")
    dist = distance_travelled(G[:, :3, 3])
    starts = np.arange(0, len(G), max(1, int(step)))
    ends = np.searchsorted(dist, dist[starts] + delta_m, side="left")
    ok = ends < len(G)
    starts, ends = starts[ok], ends[ok]
    if starts.size == 0:
        log.warning("rpe: trajectory (%.1f m) shorter than a %.1f m segment", dist[-1], delta_m)
        return {"t_rel_percent": None, "r_rel_deg_per_100m": None, "n_segments": 0}
    d_gt = _inv_poses(G[starts]) @ G[ends]
    d_est = _inv_poses(E[starts]) @ E[ends]
    err = _inv_poses(d_est) @ d_gt
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / delta_m
    r_err = np.degrees(_rotation_angle_rad(err[:, :3, :3])) / delta_m
    return {
        "t_rel_percent": _num(100.0 * np.mean(t_err)),
        "r_rel_deg_per_100m": _num(100.0 * np.mean(r_err)),
        "n_segments": int(starts.size),
    }


# --------------------------------------------------------------------------- comparison
def _estimate_names(est_paths: Sequence[str | Path]) -> list[str]:
    names: list[str] = []
    for i, p in enumerate(est_paths):
        name = Path(p).stem
        names.append(name if name not in names else f"{name}#{i}")
    return names


def _match(
    gt_path: Path,
    t_gt: np.ndarray | None,
    T_gt: np.ndarray,
    est_path: Path,
    t_est: np.ndarray | None,
    T_est: np.ndarray,
    max_dt_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Matched (gt, est) poses: by timestamps when both files have them, else by index."""
    if t_gt is not None and t_est is not None:
        i_gt, i_est = associate(t_gt, t_est, max_dt_s)
        if i_gt.size == 0:
            raise DataError(
                f"no timestamps of {est_path} within {max_dt_s} s of those of {gt_path}"
            )
        if i_gt.size < len(T_est):
            log.warning(
                "%s: %d of %d poses matched a ground-truth timestamp of %s",
                est_path,
                i_gt.size,
                len(T_est),
                gt_path,
            )
        return T_gt[i_gt], T_est[i_est]
    if len(T_gt) != len(T_est):
        raise DataError(
            f"without timestamps poses are matched by index, but {gt_path} has {len(T_gt)} "
            f"poses and {est_path} has {len(T_est)}"
        )
    return T_gt, T_est


def compare(
    gt_path: str | Path,
    est_paths: Sequence[str | Path],
    align: bool = False,
    fmt: str = "auto",
    delta_m: float = 100.0,
    max_dt_s: float = 0.02,
    per_frame: bool = False,
) -> dict[str, Any]:
    """Drift metrics of estimated trajectory files against a ground-truth file.

    Frames are matched by timestamps when both files are TUM, else by index (the files must
    then have the same length). ``align``: each estimate is first moved by the rigid Umeyama
    fit of its positions onto the truth. Per estimate: ``path``, ``n`` (matched frames),
    ``n_poses``, ``ate`` (:func:`ate`), ``rpe`` (:func:`rpe` over ``delta_m``) and
    ``error_vs_distance`` (:func:`error_vs_distance` without the per-frame arrays unless
    ``per_frame``). JSON-serialisable.
    """
    gt_path = Path(gt_path)
    t_gt, T_gt = read_trajectory(gt_path, fmt)
    out: dict[str, Any] = {
        "gt": str(gt_path),
        "n_gt": len(T_gt),
        "align": bool(align),
        "delta_m": float(delta_m),
        "estimates": {},
    }
    for name, est_path in zip(_estimate_names(est_paths), est_paths, strict=True):
        est_path = Path(est_path)
        t_est, T_est = read_trajectory(est_path, fmt)
        G, E = _match(gt_path, t_gt, T_gt, est_path, t_est, T_est, max_dt_s)
        alignment = None
        if align:
            if len(G) < 2:
                raise DataError(f"{est_path}: alignment needs at least 2 matched poses")
            R, t, _ = align_umeyama(E[:, :3, 3], G[:, :3, 3])
            E = apply_alignment(E, R, t)
            alignment = {"R": R.tolist(), "t_m": t.tolist()}
        evd = error_vs_distance(G[:, :3, 3], E[:, :3, 3], bin_m=delta_m)
        if per_frame:
            evd["distance_m"] = evd["distance_m"].tolist()
            evd["error_m"] = evd["error_m"].tolist()
        else:
            del evd["distance_m"], evd["error_m"]
        entry: dict[str, Any] = {
            "path": str(est_path),
            "n": len(G),
            "n_poses": len(T_est),
            "ate": ate(G[:, :3, 3], E[:, :3, 3]),
            "rpe": rpe(G, E, delta_m=delta_m),
            "error_vs_distance": evd,
        }
        if alignment is not None:
            entry["alignment"] = alignment
        out["estimates"][name] = entry
    return out


def drift_report(
    gt_path: str | Path,
    est_paths: Sequence[str | Path],
    align: bool = False,
    fmt: str = "auto",
    delta_m: float = 100.0,
) -> tuple[dict[str, Any], list[list[Any]]]:
    """What ``sibcl-fg drift`` prints and writes: the :func:`compare` dict and one table row
    per estimate, columns :data:`DRIFT_COLUMNS` (numbers as floats, None when undefined)."""
    result = compare(gt_path, est_paths, align=align, fmt=fmt, delta_m=delta_m)
    rows = [
        [
            name,
            e["n"],
            e["ate"]["rmse_m"],
            e["ate"]["median_m"],
            e["rpe"]["t_rel_percent"],
            e["rpe"]["r_rel_deg_per_100m"],
            e["error_vs_distance"]["slope_m_per_100m"],
        ]
        for name, e in result["estimates"].items()
    ]
    return result, rows


__all__ = [
    "DRIFT_COLUMNS",
    "align_umeyama",
    "apply_alignment",
    "associate",
    "ate",
    "compare",
    "detect_format",
    "distance_travelled",
    "drift_line",
    "drift_report",
    "error_vs_distance",
    "position_errors",
    "quat_to_rotation",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "rotation_to_quat",
    "rpe",
    "write_kitti",
    "write_tum",
]
