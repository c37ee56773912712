"""Training's validation: the model on the first validation frames, and their score.

:func:`validation_records` runs the model on the first ``val_max_frames`` frames of the
validation split, each rank every ``world_size``-th frame, and gathers the per-frame records
on every rank; :func:`validation_score` is the number ``best.pt`` is chosen by (lower is
better): the median camera position error in metres or the mean validation loss;
:func:`drive_medians` breaks the frames down by drive (a validation town each), since a pooled
median can improve while one town's longitudinal error gets worse.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from sibcl_fg.eval.metrics import LOST_M
from sibcl_fg.eval.single_frame import run_frames
from sibcl_fg.runtime import DistContext
from sibcl_fg.training.config import TrainConfig


def validation_records(
    model: torch.nn.Module, ds: Dataset, cfg: TrainConfig, ctx: DistContext
) -> list[dict[str, Any]]:
    """Per-frame records of the first ``cfg.val_max_frames`` frames of ``ds``, in frame order,
    on every rank (``with_loss`` when the score is the loss)."""
    n_val = len(ds) if cfg.val_max_frames is None else min(len(ds), cfg.val_max_frames)
    indices = list(range(n_val))[ctx.rank :: ctx.world_size]
    recs = run_frames(model, ds, indices, ctx.device, cfg.val_batch_size, cfg.num_workers,
                      with_loss=cfg.best_metric == "loss")  # fmt: skip
    return sorted((r for part in ctx.gather(recs) for r in part), key=lambda r: r["index"])


@contextmanager
def solver_iterations(model: torch.nn.Module, n: int | None) -> Iterator[None]:
    """Run the block with the model's LM at ``n`` iterations a level (None: as configured);
    the solver's config is restored afterwards, also on an error."""
    solver = getattr(getattr(model, "module", model), "solver", None)
    if n is None or solver is None:
        yield
        return
    old = solver.cfg
    solver.cfg = dataclasses.replace(old, iterations=int(n))
    try:
        yield
    finally:
        solver.cfg = old


def position_median(records: list[dict[str, Any]]) -> float:
    """Median camera position error (m) of per-frame records (non-finite -> inf)."""
    d = [math.hypot(r["lateral_m"], r["longitudinal_m"]) for r in records]
    d = [v if math.isfinite(v) else math.inf for v in d]
    return float(np.median(d)) if d else math.inf


def drive_medians(records: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per drive (the ``date/drive`` of each record's ``frame_id``), in order of appearance:
    the frame count, the medians of the absolute lateral / longitudinal (m) and yaw (deg)
    errors, of the position error (m), and the lost share (% over ``LOST_M``)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault("/".join(str(r["frame_id"]).split("/")[:2]), []).append(r)
    out = {}
    for drive, rs in by.items():
        lat = np.abs([r["lateral_m"] for r in rs])
        lon = np.abs([r["longitudinal_m"] for r in rs])
        pos = np.nan_to_num(np.hypot(lat, lon), nan=math.inf)
        out[drive] = {
            "n_frames": len(rs),
            "lateral_m": float(np.median(lat)),
            "longitudinal_m": float(np.median(lon)),
            "position_m": position_median(rs),
            "yaw_deg": float(np.median(np.abs([r["yaw_deg"] for r in rs]))),
            "lost_pct": float(100.0 * np.count_nonzero(pos > LOST_M) / len(rs)),
        }
    return out


def validation_score(records: list[dict[str, Any]], metric: str) -> float:
    """The score of ``metric`` (``"loss"``, ``"position_median_m"`` pooled, or
    ``"worst_drive_position_m"``: the largest of the drives' median position errors, m); inf
    without frames."""
    if metric == "loss":
        losses = [r["loss"] for r in records if r["loss"] is not None]
        return float(np.mean(losses)) if losses else math.inf
    if metric == "worst_drive_position_m":
        by_drive = drive_medians(records)
        return max((d["position_m"] for d in by_drive.values()), default=math.inf)
    return position_median(records)


__all__ = [
    "drive_medians",
    "position_median",
    "solver_iterations",
    "validation_records",
    "validation_score",
]
