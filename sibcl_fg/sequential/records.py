"""Per-frame records of a sequential run and the two tables written from them.

:class:`FrameRecord` is everything kept about one processed frame. ``frames.csv`` (schema and
reader: :mod:`sibcl_fg.eval.frames_csv`) holds the records with their errors against the
truth; ``trajectory.csv`` (:data:`TRAJECTORY_COLUMNS`) the estimate as lat / lon / yaw of the
OXTS/IMU frame with its sigmas. Both are written by :func:`sibcl_fg.io.write_csv` (its
:data:`~sibcl_fg.io.FLOAT_FORMAT`; a missing or infinite number as ``nan``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.eval.frames_csv import FRAMES_COLUMNS, WRITTEN_COLUMNS, read_frames_csv
from sibcl_fg.eval.run_metrics import planar_errors
from sibcl_fg.eval.trajectory import distance_travelled
from sibcl_fg.geometry.geodesy import LocalFrame
from sibcl_fg.io import write_csv

TRAJECTORY_COLUMNS = (
    "frame", "timestamp", "lat", "lon", "yaw_deg",
    "sigma_east_m", "sigma_north_m", "sigma_yaw_deg", "fix_used",
)  # fmt: skip
"""Columns of ``trajectory.csv``."""


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def _nan33() -> np.ndarray:
    return np.full((3, 3), np.nan)


@dataclass
class FrameRecord:
    """Everything kept about one processed frame (poses: east m, north m, yaw rad)."""

    index: int
    name: str
    timestamp: float
    gt: np.ndarray  # (3,) IMU pose, local frame
    roll_pitch: np.ndarray  # (2,) rad
    height_m: float  # IMU height in the local frame
    prior: np.ndarray = field(default_factory=_nan3)  # (3,) the refinement's start
    prior_cov: np.ndarray | None = None  # (3, 3) its world covariance (m^2, m rad, rad^2)
    fix: np.ndarray = field(default_factory=_nan3)
    fix_cov: np.ndarray = field(default_factory=_nan33)
    fix_failed: bool = True
    fix_quality: float = float("nan")  # the model's quality score of the fix, [0, 1]
    # the search's logit of its strongest mode (its score: the attention-weighted mean
    # similarity over the temperature), comparable between two searches of the same frame
    fix_peak_logit: float = float("nan")
    status: str = "no_fix"
    mahalanobis2: float = float("nan")
    est: np.ndarray = field(default_factory=_nan3)
    est_cov: np.ndarray = field(default_factory=_nan33)
    outlier: bool = False  # the fix was replaced by a simulated outlier
    # the search's other modes: poses (K, 3) and world covariances (K, 3, 3) in the local frame
    alternatives: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    alternatives_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    alternatives_logit: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,)
    hypothesis: int = 0  # the candidate the online fusion used (0: the fix)
    # the anchor fix (SmoothConfig.anchor_every_frames): from the frame's own coarse prior
    anchor: np.ndarray = field(default_factory=_nan3)
    anchor_cov: np.ndarray = field(default_factory=_nan33)
    anchor_m2: float = float("nan")  # its Mahalanobis^2 to the online prediction
    # the anchor search's volume (SmoothConfig.anchor_accumulate_frames): log-probabilities
    # (K, W, W) and their lattice (:data:`~sibcl_fg.sequential.accumulate.LATTICE_FIELDS`);
    # empty / NaN: none kept
    anchor_volume: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0), np.float32))
    anchor_lattice: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    anchor_accumulated: int = 0  # the volumes the anchor was accumulated from (0: none)
    # what restarted the online smoother at this frame: "anchors" (its refuting anchors) or
    # "fixes" (the loop's own dissenting first fixes, SmoothConfig.dissent_relocalize_after);
    # "" when nothing did (:attr:`relocalized`)
    restarted_by: str = ""
    # why refuting anchors did not restart it at this frame: "dissent" (the loop's dissenting
    # first fixes contradict them, SmoothConfig.anchor_dissent_check), "consensus" (its
    # first fixes agree with it, SmoothConfig.anchor_consensus_veto) or "probe" (the probe
    # of their place, ending here, scored no better than the loop); "" otherwise
    restart_refused: str = ""
    # the probe of refuting anchors (SmoothConfig.anchor_probe_frames): its step at this frame
    # (0 the frame the anchors refuted the loop at, then 1, 2, ...; -1: no probe), its pose
    # (the anchors' pose moved here by the odometry), the covariance a restart would get,
    # and the probe's fix searched around that pose with its search logit
    probe_step: int = -1
    probe: np.ndarray = field(default_factory=_nan3)
    probe_cov: np.ndarray = field(default_factory=_nan33)
    probe_fix: np.ndarray = field(default_factory=_nan3)
    probe_peak_logit: float = float("nan")
    # the causal batch's pose and world covariance of the frame before, which the online
    # smoother restarted from before this frame's prediction (SmoothConfig.
    # rebatch_every_frames); NaN: no restart
    restart_pose: np.ndarray = field(default_factory=_nan3)
    restart_cov: np.ndarray = field(default_factory=_nan33)

    @property
    def rebatched(self) -> bool:
        """True when the online smoother restarted from the causal batch at this frame."""
        return bool(np.all(np.isfinite(self.restart_pose)))

    @property
    def relocalized(self) -> bool:
        """True when the online smoother restarted at this frame (anchors or first fixes)."""
        return bool(self.restarted_by)

    @property
    def has_fix(self) -> bool:
        """True when the fix is a finite pose."""
        return bool(np.all(np.isfinite(self.fix)))


def stack(records: Sequence[FrameRecord], name: str) -> np.ndarray:
    """One attribute of every record, stacked (``stack(records, "est")``: (N, 3))."""
    return np.stack([getattr(r, name) for r in records])


def cell(value: Any) -> Any:
    """A table value as :func:`sibcl_fg.io.write_csv` writes it: numpy booleans and floats as
    Python ones, a non-finite number as NaN."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else math.nan
    return value


def _deg(rad: float) -> float:
    return math.degrees(rad)


def _frame_row(r: FrameRecord, k: int, a: dict[str, np.ndarray]) -> dict[str, Any]:
    """The frames.csv row of record ``r`` (number ``k``; ``a``: the drive's arrays)."""
    fs = np.sqrt(np.abs(np.diag(r.fix_cov)))  # NaN where there is no fix
    fc, cov, online = r.fix_cov, a["cov"][k], a["online"][k]
    err, perr, ferr, oerr = a["err"][k], a["err_prior"][k], a["err_fix"][k], a["err_online"][k]
    aerr = a["err_anchor"][k]
    return {
        "frame": r.name, "index": r.index, "timestamp": r.timestamp, "dist_m": a["dist"][k],
        "gt_east_m": r.gt[0], "gt_north_m": r.gt[1], "gt_yaw_deg": _deg(r.gt[2]),
        "prior_east_m": r.prior[0], "prior_north_m": r.prior[1],
        "prior_yaw_deg": _deg(r.prior[2]),
        "fix_east_m": r.fix[0], "fix_north_m": r.fix[1], "fix_yaw_deg": _deg(r.fix[2]),
        "fix_sigma_east_m": fs[0], "fix_sigma_north_m": fs[1],
        "fix_sigma_yaw_deg": _deg(fs[2]), "fix_status": r.status,
        "fix_mahalanobis2": r.mahalanobis2,
        "fix_cov_ee": fc[0, 0], "fix_cov_en": fc[0, 1], "fix_cov_ey": fc[0, 2],
        "fix_cov_nn": fc[1, 1], "fix_cov_ny": fc[1, 2], "fix_cov_yy": fc[2, 2],
        "est_east_m": r.est[0], "est_north_m": r.est[1], "est_yaw_deg": _deg(r.est[2]),
        "cov_ee": cov[0, 0], "cov_en": cov[0, 1], "cov_nn": cov[1, 1], "cov_yy": cov[2, 2],
        "err_lateral_m": err[0], "err_longitudinal_m": err[1], "err_yaw_deg": err[2],
        "prior_err_lateral_m": perr[0], "prior_err_longitudinal_m": perr[1],
        "prior_err_yaw_deg": perr[2],
        "fix_err_lateral_m": ferr[0], "fix_err_longitudinal_m": ferr[1],
        "fix_err_yaw_deg": ferr[2],
        "online_east_m": online[0], "online_north_m": online[1],
        "online_yaw_deg": _deg(online[2]),
        "online_err_lateral_m": oerr[0], "online_err_longitudinal_m": oerr[1],
        "online_err_yaw_deg": oerr[2],
        "fix_outlier": r.outlier,
        "anchor_east_m": r.anchor[0], "anchor_north_m": r.anchor[1],
        "anchor_yaw_deg": _deg(r.anchor[2]),
        "anchor_err_lateral_m": aerr[0], "anchor_err_longitudinal_m": aerr[1],
        "anchor_err_yaw_deg": aerr[2], "anchor_mahalanobis2": r.anchor_m2,
        "relocalized": r.relocalized, "fix_hypothesis": r.hypothesis,
    }  # fmt: skip


def frames_rows(records: Sequence[FrameRecord], online: np.ndarray) -> list[dict[str, Any]]:
    """The rows of ``frames.csv``; ``online`` (N, 3): the online estimates of an offline run
    (NaN otherwise)."""
    gt = stack(records, "gt")
    a = {
        "cov": stack(records, "est_cov"),
        "online": online,
        "err": planar_errors(stack(records, "est"), gt),
        "err_prior": planar_errors(stack(records, "prior"), gt),
        "err_fix": planar_errors(stack(records, "fix"), gt),
        "err_online": planar_errors(online, gt),
        "err_anchor": planar_errors(stack(records, "anchor"), gt),
        "dist": distance_travelled(gt[:, :2]),
    }
    return [_frame_row(r, k, a) for k, r in enumerate(records)]


def trajectory_rows(records: Sequence[FrameRecord], frame: LocalFrame) -> list[dict[str, Any]]:
    """The rows of ``trajectory.csv``: the estimates as lat / lon of the drive's ``frame``."""
    est = stack(records, "est")
    cov = stack(records, "est_cov")
    lat, lon, _ = frame.to_latlon(np.concatenate([est[:, :2], np.zeros((len(est), 1))], 1))
    sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    return [{
        "frame": r.name, "timestamp": r.timestamp, "lat": float(lat[k]), "lon": float(lon[k]),
        "yaw_deg": _deg(math.remainder(r.est[2], 2 * math.pi)),
        "sigma_east_m": sig[k, 0], "sigma_north_m": sig[k, 1],
        "sigma_yaw_deg": _deg(sig[k, 2]), "fix_used": r.status == "used",
    } for k, r in enumerate(records)]  # fmt: skip


def write_table(path: str | Path, columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> Path:
    """Write ``rows`` (mappings by column) as a CSV table (:func:`cell`, :func:`write_csv`)."""
    return write_csv(path, columns, ([cell(r.get(c)) for c in columns] for r in rows))


__all__ = [
    "FRAMES_COLUMNS",
    "WRITTEN_COLUMNS",
    "TRAJECTORY_COLUMNS",
    "FrameRecord",
    "cell",
    "frames_rows",
    "read_frames_csv",
    "stack",
    "trajectory_rows",
    "write_table",
]
