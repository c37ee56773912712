"""The paper's localization metrics (SIBCL, Table I): per-frame errors and their statistics.

:func:`frame_errors` gives the per-frame errors of estimated poses against a batch's truth.
The statistics take per-frame errors: ``lateral`` and ``longitudinal`` in metres (the
components of the camera position error along the true camera's right and forward axes on the
ground plane) and ``yaw`` in degrees (wrapped heading difference). Signs do not matter: every
statistic is taken on the absolute values. A non-finite error (a frame whose estimate is NaN)
counts as an infinitely large error: it lowers the recalls and pushes the median up, it is
never dropped.

* :func:`axis_stats`: median, mean, 90th percentile and recalls (percent of frames whose
  error is at most each threshold) of one axis.
* :func:`metrics_dict`: the ``metrics.json`` document of ``sibcl-fg evaluate``, in the required
  exact shape (``n_frames``, ``n_failed``, ``lateral``, ``longitudinal``, ``yaw``,
  ``runtime_ms``) plus extras under other top-level keys (``p90``, ``mean``, ``initial``,
  ``improvement_p90``).
* :func:`table_row`, :func:`table_header`: the paper's Table I row as Markdown text;
  :func:`print_table`: the same as a rich table on the console.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sibcl_fg.eval import report
from sibcl_fg.geometry.map_pose import MapPose, heading_of, pose_errors

if TYPE_CHECKING:
    from sibcl_fg.data.sample import Sample

POSITION_THRESHOLDS_M: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
"""Recall thresholds of the lateral and longitudinal errors (m), as in Table I."""
YAW_THRESHOLDS_DEG: tuple[float, ...] = (1.0, 2.0, 4.0)
"""Recall thresholds of the yaw error (deg), as in Table I."""
AXES: tuple[str, ...] = ("lateral", "longitudinal", "yaw")


def frame_errors(batch: Sample, pose: torch.Tensor) -> dict[str, np.ndarray]:
    """Signed per-frame errors of IMU poses ``pose`` (B, 3) (east, north, yaw rad) against the
    batch's truth: ``lateral`` / ``longitudinal`` (m) = the camera position error along the true
    camera's right / forward axes on the ground, ``yaw_deg`` = wrapped yaw difference (deg),
    ``east`` / ``north`` (m) = the IMU position error in the map frame, ``heading_deg`` = the
    true camera heading (deg, 0 = east, counter-clockwise)."""
    gt = batch.pose_gt
    est = MapPose(pose.detach().to(device=gt.device, dtype=gt.dtype).reshape(gt.data.shape))
    T_gt = batch.T_cam2enu(gt)
    T_est = batch.T_cam2enu(est)
    heading = heading_of(T_gt.R, 2)
    cam_gt = torch.cat([T_gt.t[..., :2], gt.yaw[..., None]], -1)
    cam_est = torch.cat([T_est.t[..., :2], est.yaw[..., None]], -1)
    err = pose_errors(cam_est, cam_gt, heading)
    d_en = est.xy - gt.xy

    def np1(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().double().numpy().reshape(-1)

    return {
        "lateral": np1(err["lateral"]),
        "longitudinal": np1(err["longitudinal"]),
        "yaw_deg": np1(err["yaw_deg"]),
        "east": np1(d_en[..., 0]),
        "north": np1(d_en[..., 1]),
        "heading_deg": np1(torch.rad2deg(heading)),
    }


def threshold_key(t: float) -> str:
    """The JSON key of a threshold: ``0.25 -> "0.25"``, ``1.0 -> "1"``."""
    return f"{float(t):g}"


def _abs_errors(values: Any) -> np.ndarray:
    """|values| as float64 (N,), NaN -> +inf (a failed estimate is never within a threshold)."""
    a = np.abs(np.asarray(values, dtype=np.float64).reshape(-1))
    a[np.isnan(a)] = np.inf
    return a


def _num(x: float) -> float | None:
    """A JSON-safe number: finite floats stay, NaN / inf become None."""
    x = float(x)
    return x if math.isfinite(x) else None


def recall(errors: Any, threshold: float) -> float:
    """Percent of frames whose |error| <= threshold (0 for no frames)."""
    a = _abs_errors(errors)
    if a.size == 0:
        return 0.0
    return float(100.0 * np.count_nonzero(a <= threshold) / a.size)


def axis_stats(errors: Any, thresholds: Sequence[float]) -> dict[str, Any]:
    """``{"median", "mean", "p90", "max", "recall": {key: %}}`` of |errors| (None when empty or
    infinite)."""
    a = _abs_errors(errors)
    if a.size == 0:
        nan = float("nan")
        med = mean = p90 = mx = nan
    else:
        med = float(np.median(a))
        # interpolation between an infinite and a finite error is undefined: take the next
        # order statistic then
        method = "linear" if np.all(np.isfinite(a)) else "higher"
        p90 = float(np.percentile(a, 90.0, method=method))
        mean = float(np.mean(a))
        mx = float(np.max(a))
    return {
        "median": _num(med),
        "mean": _num(mean),
        "p90": _num(p90),
        "max": _num(mx),
        "recall": {threshold_key(t): recall(a, t) for t in thresholds},
    }


LOST_M = 5.0
"""m: a frame whose position error exceeds this is lost (share reported next to the medians)."""


def bootstrap_ci(
    values: Any, stat: Any = np.median, n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float | None, float | None]:
    """Percentile bootstrap interval of ``stat`` over the frames (resampled with replacement;
    a fixed ``seed`` makes it reproducible). ``(None, None)`` for fewer than 2 finite values."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a = a[~np.isnan(a)]
    if a.size < 2:
        return None, None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(int(n_boot), a.size))
    boot = np.asarray(stat(a[idx], axis=1), dtype=np.float64)
    lo, hi = np.percentile(boot, [50 * (1 - level), 50 * (1 + level)])
    return _num(lo), _num(hi)


def signed_stats(values: Any) -> dict[str, Any]:
    """Median and mean of signed errors with 95 % bootstrap intervals (the bias of an axis)."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    if a.size == 0:
        none = [None, None]
        return {"median": None, "mean": None, "ci95_median": none, "ci95_mean": list(none)}
    return {
        "median": _num(np.median(a)),
        "mean": _num(np.mean(a)),
        "ci95_median": list(bootstrap_ci(a, np.median)),
        "ci95_mean": list(bootstrap_ci(a, np.mean)),
    }


def _thresholds(axis: str) -> tuple[float, ...]:
    return YAW_THRESHOLDS_DEG if axis == "yaw" else POSITION_THRESHOLDS_M


def _required_shape(stats: Mapping[str, Any]) -> dict[str, Any]:
    return {"median": stats["median"], "recall": dict(stats["recall"])}


def _mean_ms(x: Any) -> float | None:
    """Mean of the finite per-frame run times (None when not given or none is finite)."""
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    return _num(a.mean()) if a.size else None


def _count_failed(failed: Any, n: int) -> int:
    if failed is None:
        return 0
    f = np.asarray(failed, dtype=bool).reshape(-1)
    if f.size != n:
        raise ValueError(f"failed has {f.size} entries for {n} frames")
    return int(np.count_nonzero(f))


def _initial_block(
    initial: Mapping[str, Any], final_stats: Mapping[str, Mapping[str, Any]], n: int
) -> tuple[dict[str, Any], dict[str, float | None]]:
    """``initial`` (the prior's statistics, without ``max``) and ``improvement_p90`` (initial
    p90 / final p90 per axis) of :func:`metrics_dict`."""
    init_stats = {axis: axis_stats(initial[axis], _thresholds(axis)) for axis in AXES}
    for axis, s in init_stats.items():
        if len(_abs_errors(initial[axis])) != n:
            raise ValueError(f"init_{axis} has {len(_abs_errors(initial[axis]))} entries "
                             f"for {n} frames")  # fmt: skip
        del s["max"]
    ratio = {}
    for axis in AXES:
        p_init, p_final = init_stats[axis]["p90"], final_stats[axis]["p90"]
        ok = p_init is not None and p_final is not None and p_final > 0
        ratio[axis] = _num(p_init / p_final) if ok else None
    return init_stats, ratio


def metrics_dict(
    lateral: Any,
    longitudinal: Any,
    yaw_deg: Any,
    failed: Any = None,
    gafe_ms: Any = None,
    lm_ms: Any = None,
    init_lateral: Any = None,
    init_longitudinal: Any = None,
    init_yaw_deg: Any = None,
) -> dict[str, Any]:
    """The ``metrics.json`` document from per-frame arrays.

    ``lateral``, ``longitudinal`` (m) and ``yaw_deg`` (deg) are the final errors, one per frame
    (signed or not); ``failed`` (bool per frame) counts ``n_failed`` (failed frames stay in the
    statistics with whatever pose the solver returned); ``gafe_ms`` / ``lm_ms`` are per-frame
    run times, averaged into ``runtime_ms`` (None when not given); ``init_*`` are the errors of
    the initial poses, summarised under ``initial`` with ``improvement_p90`` = initial p90 /
    final p90 per axis (the goal: >= 3 on every axis).

    Shape (the required keys first, then the extras)::

        {"n_frames": int, "n_failed": int,
         "lateral": {"median": m, "recall": {"0.25": %, "0.5": %, "1": %, "2": %}},
         "longitudinal": {same}, "yaw": {"median": deg, "recall": {"1": %, "2": %, "4": %}},
         "runtime_ms": {"gafe": ms, "lm": ms},
         "p90": {"lateral": m, "longitudinal": m, "yaw": deg}, "mean": {...}, "max": {...},
         "initial": {"lateral": {"median", "p90", "recall"}, ...}, "improvement_p90": {...}}
    """
    final = {"lateral": lateral, "longitudinal": longitudinal, "yaw": yaw_deg}
    sizes = {k: _abs_errors(v).size for k, v in final.items()}
    n = sizes["lateral"]
    if len(set(sizes.values())) != 1:
        raise ValueError(f"per-frame arrays differ in length: {sizes}")
    n_failed = _count_failed(failed, n)
    stats = {axis: axis_stats(final[axis], _thresholds(axis)) for axis in AXES}
    out: dict[str, Any] = {
        "n_frames": int(n),
        "n_failed": n_failed,
        "lateral": _required_shape(stats["lateral"]),
        "longitudinal": _required_shape(stats["longitudinal"]),
        "yaw": _required_shape(stats["yaw"]),
        "runtime_ms": {"gafe": _mean_ms(gafe_ms), "lm": _mean_ms(lm_ms)},
        "p90": {axis: stats[axis]["p90"] for axis in AXES},
        "mean": {axis: stats[axis]["mean"] for axis in AXES},
        "max": {axis: stats[axis]["max"] for axis in AXES},
        "ci95_median": {
            axis: list(bootstrap_ci(_abs_errors(final[axis]), np.median)) for axis in AXES
        },
        "signed": {axis: signed_stats(final[axis]) for axis in AXES},
    }
    pos = np.hypot(_abs_errors(lateral), _abs_errors(longitudinal))
    out["lost_pct"] = float(100.0 * np.count_nonzero(pos > LOST_M) / max(pos.size, 1))
    out["position_median_m"] = _num(np.median(pos)) if pos.size else None
    initial = {"lateral": init_lateral, "longitudinal": init_longitudinal, "yaw": init_yaw_deg}
    if all(v is not None for v in initial.values()):
        out["initial"], out["improvement_p90"] = _initial_block(initial, stats, n)
    return out


# --------------------------------------------------------------------------- Table I
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    *[("lateral", c) for c in ("median", "0.25", "0.5", "1", "2")],
    *[("longitudinal", c) for c in ("median", "0.25", "0.5", "1", "2")],
    *[("yaw", c) for c in ("median", "1", "2", "4")],
)
"""Table I columns in order: (axis, "median" or a recall threshold key)."""


def _column_label(axis: str, col: str) -> str:
    short = {"lateral": "lat", "longitudinal": "lon", "yaw": "yaw"}[axis]
    if col == "median":
        return f"{short} med ({'deg' if axis == 'yaw' else 'm'})"
    return f"{short} R@{col}{'deg' if axis == 'yaw' else 'm'} (%)"


def table_cells(metrics: Mapping[str, Any]) -> list[str]:
    """The Table I numbers of one ``metrics_dict`` as strings (median 2 decimals, recall %)."""
    cells = []
    for axis, col in TABLE_COLUMNS:
        if col == "median":
            v = metrics[axis]["median"]
            cells.append("n/a" if v is None else f"{v:.2f}")
        else:
            cells.append(f"{metrics[axis]['recall'][col]:.2f}")
    return cells


def table_header() -> str:
    """The Markdown header (and separator) of :func:`table_row`."""
    labels = ["method", *(_column_label(a, c) for a, c in TABLE_COLUMNS)]
    return "| " + " | ".join(labels) + " |\n|" + "---|" * len(labels)


def table_row(metrics: Mapping[str, Any], name: str = "SIBCL (ours)") -> str:
    """The paper's Table I row as a Markdown table row: lateral median / R@0.25 / R@0.5 /
    R@1 / R@2, longitudinal the same, yaw median / R@1 / R@2 / R@4 (m, deg, %)."""
    return "| " + " | ".join([name, *table_cells(metrics)]) + " |"


def print_table(
    rows: Mapping[str, Mapping[str, Any]], title: str = "Table I", console: Any = None
) -> Any:
    """Print ``{name: metrics_dict}`` as a rich Table I (returns the rich Table;
    :func:`sibcl_fg.eval.report.print_table`)."""
    header = ["method", *(_column_label(a, c) for a, c in TABLE_COLUMNS)]
    cells = [[name, *table_cells(m)] for name, m in rows.items()]
    return report.print_table(title, header, cells, console=console)


__all__ = [
    "AXES",
    "LOST_M",
    "bootstrap_ci",
    "frame_errors",
    "signed_stats",
    "POSITION_THRESHOLDS_M",
    "TABLE_COLUMNS",
    "YAW_THRESHOLDS_DEG",
    "axis_stats",
    "metrics_dict",
    "print_table",
    "recall",
    "table_cells",
    "table_header",
    "table_row",
    "threshold_key",
]
