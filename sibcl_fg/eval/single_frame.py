"""The paper's single-frame evaluation loop: a model on frames of a dataset, one record a frame.

:func:`run_frames` runs the model (eval mode, no gradients) over ``dataset[indices]`` in
batches and turns every batch into plain per-frame records (:func:`records_of_batch`, the
columns of :data:`sibcl_fg.eval.per_frame.CSV_COLUMNS` plus ``loss``): the errors of the
initial and final poses (:func:`sibcl_fg.eval.metrics.frame_errors`), the covariance, the
estimated and true positions in WGS84, per-frame run times and the quality features.
:func:`metrics_of_records` summarises records as the ``metrics.json`` document. Used by
``sibcl-fg evaluate`` and by training's validation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Subset
from tqdm import tqdm

from sibcl_fg.data.build import frame_key
from sibcl_fg.data.registry import make_loader
from sibcl_fg.data.sample import Sample
from sibcl_fg.eval.metrics import frame_errors, metrics_dict
from sibcl_fg.geometry.geodesy import LocalFrame


def _frame_keys(ids: dict[str, Any], n: int) -> list[str]:
    if "key" in ids:
        return [str(k) for k in ids["key"]]
    return [frame_key({k: v[i] for k, v in ids.items()}) for i in range(n)]


def _latlon(batch: Sample, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame (east, north) (B, 2) -> WGS84 (lat, lon) deg with each sample's
    georeference (scaled Mercator at ``sat_center_latlon``, origin there)."""
    ref = batch.sat_center_latlon.detach().cpu().double().numpy().reshape(-1, 2)
    lat = np.empty(len(xy))
    lon = np.empty(len(xy))
    for i, (la0, lo0) in enumerate(ref):
        la, lo, _ = LocalFrame(float(la0), float(lo0)).to_latlon(np.asarray(xy[i], np.float64))
        lat[i], lon[i] = float(la), float(lo)
    return lat, lon


def _as_numpy(x: Any, shape: tuple[int, ...], fill: float) -> np.ndarray:
    if x is None:
        return np.full(shape, fill)
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64).reshape(shape)


def _per_frame_ms(timing: dict[str, Any], key: str, n: int) -> float | None:
    """A batch's run time ``timing[key]`` (ms) shared over its ``n`` frames (None: not timed)."""
    v = timing.get(key)
    if v is None:
        return None
    v = float(v.detach().sum()) if isinstance(v, torch.Tensor) else float(v)
    return v / max(n, 1)


def records_of_batch(
    batch: Sample, pred: dict[str, Any], indices: Sequence[int], loss: float | None = None
) -> list[dict[str, Any]]:
    """One plain record per frame (the ``per_frame.csv`` columns plus ``loss``) from a CPU
    batch and the model's output."""
    n = len(indices)
    pose = pred["pose"].detach().cpu().double().reshape(n, 3)
    final = frame_errors(batch, pose)
    init = frame_errors(batch, batch.pose_init.data)
    failed = _as_numpy(pred.get("failed"), (n,), 0.0) != 0
    cov = _as_numpy(pred.get("covariance"), (n, 3, 3), float("nan"))
    timing = pred.get("timing") or {}
    gafe, lm = _per_frame_ms(timing, "gafe_ms", n), _per_frame_ms(timing, "lm_ms", n)
    search_ms = _per_frame_ms(timing, "search_ms", n)
    quality = _as_numpy(pred.get("quality"), (n,), float("nan"))
    cost = _as_numpy(pred.get("cost"), (n,), float("nan"))
    peak_mass = _as_numpy(pred.get("peak_mass"), (n,), float("nan"))
    cost_mean = _as_numpy(pred.get("cost_mean"), (n,), float("nan"))
    est_lat, est_lon = _latlon(batch, pose[:, :2].numpy())
    gt_pose = batch.pose_gt.data.detach().cpu().double().reshape(n, 3).numpy()
    gt_lat, gt_lon = _latlon(batch, gt_pose[:, :2])
    keys = _frame_keys(batch.ids, n)
    out = []
    for i in range(n):
        c = cov[i]
        out.append({
            "index": int(indices[i]),
            "frame_id": keys[i],
            "init_lateral_m": float(init["lateral"][i]),
            "init_longitudinal_m": float(init["longitudinal"][i]),
            "init_yaw_deg": float(init["yaw_deg"][i]),
            "lateral_m": float(final["lateral"][i]),
            "longitudinal_m": float(final["longitudinal"][i]),
            "yaw_deg": float(final["yaw_deg"][i]),
            "failed": int(failed[i]),
            "cov_ee": float(c[0, 0]),
            "cov_en": float(c[0, 1]),
            "cov_ey": float(c[0, 2]),
            "cov_nn": float(c[1, 1]),
            "cov_ny": float(c[1, 2]),
            "cov_yy": float(c[2, 2]),
            "est_lat_deg": float(est_lat[i]),
            "est_lon_deg": float(est_lon[i]),
            "est_yaw_deg": math.degrees(float(pose[i, 2])),
            "gt_lat_deg": float(gt_lat[i]),
            "gt_lon_deg": float(gt_lon[i]),
            "gt_yaw_deg": math.degrees(float(gt_pose[i, 2])),
            "gafe_ms": gafe,
            "lm_ms": lm,
            "east_m": float(final["east"][i]),
            "north_m": float(final["north"][i]),
            "gt_heading_deg": float(final["heading_deg"][i]),
            "quality": float(quality[i]),
            "cost": float(cost[i]),
            "search_ms": search_ms,
            "peak_mass": float(peak_mass[i]),
            "cost_mean": float(cost_mean[i]),
            "loss": loss,
        })  # fmt: skip
    return out


@torch.no_grad()
def run_frames(
    model: torch.nn.Module,
    dataset: Dataset,
    indices: Sequence[int],
    device: torch.device | str = "cpu",
    batch_size: int = 1,
    num_workers: int = 0,
    with_loss: bool = False,
    progress: bool = False,
    desc: str = "eval",
) -> list[dict[str, Any]]:
    """Run ``model`` (in eval mode, no gradients) on ``dataset[indices]``; one record per frame
    (see :func:`records_of_batch`), in ``indices`` order. ``with_loss`` adds the batch's
    ``model.loss(batch, pred)["total"]`` to its records."""
    indices = [int(i) for i in indices]
    if not indices:
        return []
    was_training = model.training
    model.eval()
    loader = make_loader(Subset(dataset, indices), batch_size, shuffle=False,
                         num_workers=num_workers)  # fmt: skip
    records: list[dict[str, Any]] = []
    pos = 0
    bar = tqdm(total=len(indices), desc=desc, unit="frame", disable=None if progress else True)
    try:
        for batch in loader:
            n = int(batch.image.shape[0])
            pred = model(batch.to(device))
            loss = None
            if with_loss:
                loss = float(model.loss(batch.to(device), pred)["total"].detach())
            records.extend(records_of_batch(batch, pred, indices[pos : pos + n], loss))
            pos += n
            bar.update(n)
    finally:
        bar.close()
        model.train(was_training)
    return records


def metrics_of_records(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`~sibcl_fg.eval.metrics.metrics_dict` of per-frame records (final and initial
    errors, failures, times)."""

    def col(name: str) -> np.ndarray:
        return np.array([np.nan if r[name] is None else r[name] for r in records], np.float64)

    def ms(name: str) -> np.ndarray | None:
        return None if any(r[name] is None for r in records) or not records else col(name)

    return metrics_dict(
        col("lateral_m"),
        col("longitudinal_m"),
        col("yaw_deg"),
        failed=col("failed") != 0,
        gafe_ms=ms("gafe_ms"),
        lm_ms=ms("lm_ms"),
        init_lateral=col("init_lateral_m"),
        init_longitudinal=col("init_longitudinal_m"),
        init_yaw_deg=col("init_yaw_deg"),
    )


__all__ = ["metrics_of_records", "records_of_batch", "run_frames"]
