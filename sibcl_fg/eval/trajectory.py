"""Trajectory files (KITTI / TUM, as read by evo) and drift metrics of estimated trajectories.

Poses are ``T_world_cam`` (N, 4, 4): the pose of the tracked frame (camera, IMU, ...) in a
world frame, translations in metres. The metrics never assume which world axes are
horizontal: positions are compared in all three dimensions (for a ground vehicle whose height
comes from the truth, this equals the horizontal error).

* files: :func:`write_kitti` / :func:`read_kitti` (12 numbers a line: the row-major 3x4
  ``[R | t]``), :func:`write_tum` / :func:`read_tum` (``t x y z qx qy qz qw``),
  :func:`read_trajectory` (format by column count).
* rotations: :func:`rotation_to_quat` (xyzw, w >= 0) and :func:`quat_to_rotation`.
* association and alignment: :func:`associate` (nearest timestamps), :func:`align_umeyama`.
* metrics: :func:`distance_travelled`, :func:`ate` (absolute trajectory error),
  :func:`error_vs_distance` (drift: error growth with distance), :func:`rpe` (KITTI-style
  relative error over segments of a given length).
* :func:`compare` / :func:`drift_report`: the ``sibcl-fg drift`` command's JSON and table.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.io import atomic_write_text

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

_FMT_COLUMNS = {"kitti": 12, "tum": 8}


# --------------------------------------------------------------------------- helpers
def _num(x: Any) -> float | None:
    """A JSON-safe number: finite floats stay, NaN / inf / None become None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _as_poses(T_world_cam: Any, what: str = "T_world_cam") -> np.ndarray:
    """(N, 4, 4) float64 from (N, 4, 4) or (N, 3, 4)."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{what} must have shape (N, 4, 4) or (N, 3, 4), got {T.shape}")
    if T.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (len(T), 1, 4))
        T = np.concatenate([T, bottom], axis=1)
    return T


def _make_poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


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


def _read_table(path: str | Path, allowed_columns: Sequence[int]) -> np.ndarray:
    """Numbers of a whitespace (or comma) separated text file, one row a line.

    Blank lines and ``#`` comments are skipped; every row must have the same number of columns,
    one of ``allowed_columns``, and only finite numbers. Errors name the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise DataError(f"{path}: cannot read trajectory file: {e}") from e
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not a text file ({e})") from e
    rows: list[list[float]] = []
    ncols: int | None = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].replace(",", " ").split()
        if not content:
            continue
        if ncols is None:
            if len(content) not in allowed_columns:
                want = " or ".join(str(c) for c in allowed_columns)
                raise DataError(
                    f"{path}:{lineno}: expected {want} numbers a line, got {len(content)}"
                )
            ncols = len(content)
        elif len(content) != ncols:
            raise DataError(
                f"{path}:{lineno}: expected {ncols} numbers (as on the first line), "
                f"got {len(content)}"
            )
        try:
            values = [float(tok) for tok in content]
        except ValueError:
            bad = next(tok for tok in content if not _is_float(tok))
            raise DataError(f"{path}:{lineno}: not a number: {bad!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"{path}:{lineno}: non-finite value (nan / inf)")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: no poses in trajectory file")
    return np.asarray(rows, dtype=np.float64)


def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a.reshape(len(a), -1)))[0, 0])
        raise ValueError(f"{what}: non-finite value in row {bad}")


# --------------------------------------------------------------------------- rotations
def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (x, y, z, w), w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method: each matrix uses the branch with the largest diagonal term, which keeps
    the division well conditioned for every rotation (including 180 deg turns).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {R.shape}")
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    r00, r01, r02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    r10, r11, r12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    r20, r21, r22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    tr = r00 + r11 + r22
    # (branch, sample, xyzw): unnormalised quaternion of each branch
    cand = np.stack(
        [
            np.stack([r21 - r12, r02 - r20, r10 - r01, 1.0 + tr], -1),
            np.stack([1.0 + r00 - r11 - r22, r01 + r10, r02 + r20, r21 - r12], -1),
            np.stack([r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21, r02 - r20], -1),
            np.stack([r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22, r10 - r01], -1),
        ]
    )
    branch = np.argmax(np.stack([tr, r00, r11, r22], -1), axis=-1)
    q = cand[branch, np.arange(len(m))]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)  # q and -q are the same rotation: fix w >= 0
    return q.reshape(*batch, 4)


def quat_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (x, y, z, w); normalised first,
    so either sign and any non-zero norm give the same rotation."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have shape (..., 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("zero-norm quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return R


# --------------------------------------------------------------------------- files
def write_kitti(path: str | Path, T_world_cam: np.ndarray) -> Path:
    """Write poses (N, 4, 4) or (N, 3, 4) as a KITTI trajectory: per line the 12 numbers of the
    row-major 3x4 ``[R | t]`` (evo's ``kitti`` format). Returns the path."""
    T = _as_poses(T_world_cam)
    _check_finite(T, str(path))
    lines = [" ".join(f"{v:.12g}" for v in row) for row in T[:, :3, :].reshape(len(T), 12)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_kitti(path: str | Path) -> np.ndarray:
    """Poses (N, 4, 4) of a KITTI trajectory file (12 numbers a line, ``#`` comments allowed).

    Raises DataError (a ValueError) naming the file and line for a malformed file.
    """
    rows = _read_table(path, (12,))
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    return T


def write_tum(path: str | Path, timestamps_s: np.ndarray, T_world_cam: np.ndarray) -> Path:
    """Write a TUM trajectory: per line ``t x y z qx qy qz qw`` (seconds, metres, unit
    quaternion with qw >= 0), preceded by a ``#`` header. Returns the path."""
    T = _as_poses(T_world_cam)
    t = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    if len(t) != len(T):
        raise ValueError(f"{len(t)} timestamps for {len(T)} poses")
    _check_finite(T, str(path))
    _check_finite(t, f"{path} timestamps")
    q = rotation_to_quat(T[:, :3, :3])
    body = [
        f"{ti:.9f} " + " ".join(f"{v:.12g}" for v in (*p, *qi))
        for ti, p, qi in zip(t, T[:, :3, 3], q, strict=True)
    ]
    return atomic_write_text(path, "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(body) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps_s (N,), poses (N, 4, 4)) of a TUM trajectory file (``t x y z qx qy qz qw``;
    quaternions need not be normalised). Raises DataError naming the file and line."""
    rows = _read_table(path, (8,))
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    bad = np.flatnonzero(norms < 1e-12)
    if bad.size:
        raise DataError(f"{path}: zero quaternion on data row {int(bad[0]) + 1}")
    return rows[:, 0].copy(), _make_poses(quat_to_rotation(rows[:, 4:8]), rows[:, 1:4])


def detect_format(path: str | Path) -> str:
    """``"tum"`` (8 columns) or ``"kitti"`` (12 columns) from the first data line of a file."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as f:
            for lineno, line in enumerate(f, start=1):
                content = line.split("#", 1)[0].replace(",", " ").split()
                if not content:
                    continue
                for fmt, n in _FMT_COLUMNS.items():
                    if len(content) == n:
                        return fmt
                raise DataError(
                    f"{path}:{lineno}: {len(content)} columns: neither KITTI (12) nor TUM (8)"
                )
    except OSError as e:
        raise DataError(f"{path}: cannot read trajectory file: {e}") from e
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not a text file ({e})") from e
    raise DataError(f"{path}: no poses in trajectory file")


def read_trajectory(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray | None, np.ndarray]:
    """(timestamps_s or None, poses (N, 4, 4)) of a ``"kitti"`` or ``"tum"`` file;
    ``"auto"`` picks by the column count (8 -> TUM, 12 -> KITTI)."""
    fmt = fmt.lower()
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt == "kitti":
        return None, read_kitti(path)
    if fmt == "tum":
        return read_tum(path)
    raise ValueError(f"unknown trajectory format {fmt!r} (auto, kitti or tum)")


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


def ate(gt_xyz: np.ndarray, est_xyz: np.ndarray, align: bool = False) -> dict[str, float | None]:
    """Absolute trajectory error of positions (N, d): ``rmse_m``, ``mean_m``, ``median_m``,
    ``max_m``, ``p95_m`` of the per-frame distance. ``align``: first move the estimate by the
    rigid (no scale) Umeyama fit onto the truth."""
    gt, est = _positions_pair(gt_xyz, est_xyz)
    if align:
        R, t, _ = align_umeyama(est, gt)
        est = est @ R.T + t
    e = np.linalg.norm(est - gt, axis=1)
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
    err = np.linalg.norm(est - gt, axis=1)
    length = float(dist[-1]) if dist.size else 0.0
    slope = intercept = None
    if dist.size >= 2 and np.ptp(dist) > 0:
        A = np.stack([np.ones_like(dist), dist], axis=1)
        (a, b), *_ = np.linalg.lstsq(A, err, rcond=None)
        slope, intercept = 100.0 * float(b), float(a)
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
    "drift_report",
    "error_vs_distance",
    "quat_to_rotation",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "rotation_to_quat",
    "rpe",
    "write_kitti",
    "write_tum",
]
