"""The result of a sequential run and its ``summary.json``: counts, timing per stage and the
errors against the truth (computed by :mod:`sibcl_fg.eval.run_metrics`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.eval.run_metrics import outage_report, trajectory_metrics
from sibcl_fg.geometry.geodesy import LocalFrame

from .config import SmoothConfig
from .modes import MODES
from .records import FrameRecord, stack


@dataclass
class SmoothResult:
    """Everything a finished run writes."""

    cfg: SmoothConfig  # the config the run used (the fix calibration applied)
    out_dir: Path
    records: list[FrameRecord]
    online: np.ndarray | None  # (N, 3) online estimates of a batch-smoothed run, else None
    frame: LocalFrame  # the drive's local frame
    T_cam2imu: np.ndarray  # (4, 4) the drive's camera-to-IMU calibration
    skipped: list[tuple[int, str]]  # (index, reason) of the frames that could not be read
    n_bridged: int  # odometry steps bridged over a skipped frame
    timing: dict[str, float]  # s per stage
    total_s: float
    checkpoint: Path | None  # the model's checkpoint
    sat_cache: dict[str, int] | None  # satellite window statistics (modes with fixes)
    calibration: dict[str, Any] | None  # the fix calibration applied
    batch: dict[str, Any] | None = None  # what the batch smoother did (localizer.batch_report)
    summary: dict[str, Any] = field(default_factory=dict)  # summary.json (build_summary)


def _fix_counts(records: list[FrameRecord]) -> dict[str, Any]:
    statuses: dict[str, int] = {}
    for r in records:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return {
        "used": statuses.get("used", 0),
        "rejected": sum(v for k, v in statuses.items() if k not in ("used",)),
        "by_status": statuses,
    }


def _timing(timing: dict[str, float], total_s: float, n: int) -> dict[str, Any]:
    return {
        "timing_s": {**timing, "total_s": total_s},
        "timing_ms_per_frame": {k.replace("_s", "_ms"): 1e3 * v / n for k, v in timing.items()}
        | {"total_ms": 1e3 * total_s / n},
        "frames_per_s": n / total_s if total_s > 0 else None,
    }


def _local_frame(frame: LocalFrame) -> dict[str, Any]:
    return {
        "lat0": frame.lat0,
        "lon0": frame.lon0,
        "alt0": frame.alt0,
        "scale": frame.scale,
        "kind": "KITTI devkit scaled Mercator (ENU)",
    }


def build_summary(r: SmoothResult) -> dict[str, Any]:
    """The contents of ``summary.json``."""
    cfg, records = r.cfg, r.records
    gt, est = stack(records, "gt"), stack(records, "est")
    summary: dict[str, Any] = {
        "mode": cfg.mode,
        "drive": cfg.drive,
        "root": str(cfg.root),
        "checkpoint": str(r.checkpoint) if r.checkpoint else None,
        "n_frames": len(records),
        "frames_skipped": [{"index": i, "reason": why} for i, why in r.skipped],
        "n_bridged": r.n_bridged,
        "fixes": _fix_counts(records),
        "local_frame": _local_frame(r.frame),
        "metrics": trajectory_metrics(est, gt),
        "metrics_prior": trajectory_metrics(stack(records, "prior"), gt),
        "metrics_fixes": trajectory_metrics(stack(records, "fix"), gt),
        **_timing(r.timing, r.total_s, len(records)),
    }
    if r.online is not None:
        summary["metrics_online"] = trajectory_metrics(r.online, gt)
    if cfg.outages_s:
        stamps = np.array([x.timestamp for x in records])
        summary["outages"] = outage_report(stamps, est, gt, cfg.outages_s)
    if cfg.fix_outlier_fraction > 0:
        summary["simulated_outliers"] = {
            "fraction": cfg.fix_outlier_fraction,
            "n": sum(x.outlier for x in records),
            "used": sum(x.outlier and x.status == "used" for x in records),
        }
    fused = MODES[cfg.mode].fuse  # anchors and restarts exist in the fused modes only
    if cfg.anchor_every_frames and fused:
        anchor = stack(records, "anchor")
        summary["anchors"] = {
            "every_frames": cfg.anchor_every_frames,
            "warmup_frames": cfg.anchor_warmup_frames,
            "n": int(np.isfinite(anchor).all(1).sum()),
            "relocalizations": [x.name for x in records if x.restarted_by == "anchors"],
            "metrics": trajectory_metrics(anchor, gt),
        }
    if fused:
        summary["online_restarts"] = {
            "rebatch_every_frames": cfg.rebatch_every_frames,
            "rebatch": [x.name for x in records if x.rebatched],
            "anchors": [x.name for x in records if x.restarted_by == "anchors"],
            "dissent_relocalize_after": cfg.dissent_relocalize_after,
            "fixes": [x.name for x in records if x.restarted_by == "fixes"],
            # frames whose refuting anchors were overruled: by the loop's own first fixes
            # (dissent, consensus) or by the probe of their place ending there (probe)
            "anchors_refused": {
                why: [x.name for x in records if x.restart_refused == why]
                for why in ("dissent", "consensus", "probe")
            },
            "anchor_probe_frames": cfg.anchor_probe_frames,
            "probes": [x.name for x in records if x.probe_step == 0],
        }
    if r.sat_cache is not None:
        summary["sat_cache"] = dict(r.sat_cache)
    if r.calibration is not None:
        summary["calibration"] = r.calibration
    if r.batch is not None:
        summary["batch"] = dict(r.batch)
    return summary


__all__ = ["SmoothResult", "build_summary"]
