"""The ``per_frame.csv`` of an ``sibcl-fg evaluate`` run: its columns, writer and reader.

One row per split frame in split order, columns :data:`CSV_COLUMNS`: signed errors of the
initial and final poses, the solver's failed flag, the covariance of the estimate in (east m,
north m, yaw rad), the estimated and true IMU lat / lon / heading (WGS84), per-frame run times
and the fix quality features. Written by :func:`per_frame_csv` through
:func:`sibcl_fg.io.csv_text` (its one float format), read back by :func:`read_per_frame_csv`;
:func:`read_run` loads the records of an output folder for the scripts that tabulate runs.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sibcl_fg.errors import DataError
from sibcl_fg.io import csv_text, refuse_incomplete

CSV_COLUMNS: tuple[str, ...] = (
    "index",  # position of the frame in the split (0-based, after blank / comment lines)
    "frame_id",  # <date>/<drive>/<frame>.png (the split line's key)
    "init_lateral_m",
    "init_longitudinal_m",
    "init_yaw_deg",
    "lateral_m",  # final errors, signed: + = estimate right of / ahead of the true camera
    "longitudinal_m",
    "yaw_deg",  # wrapped estimate - truth, deg (counter-clockwise positive)
    "failed",  # 0 / 1: the solver's failed flag (too few valid points, non-finite values)
    "cov_ee",  # covariance of the estimate: east m^2
    "cov_en",  # east-north m^2
    "cov_ey",  # east-yaw m rad
    "cov_nn",  # north m^2
    "cov_ny",  # north-yaw m rad
    "cov_yy",  # yaw rad^2
    "est_lat_deg",  # estimated IMU position, WGS84 deg
    "est_lon_deg",
    "est_yaw_deg",  # estimated IMU heading, deg, 0 = east, counter-clockwise (OXTS yaw)
    "gt_lat_deg",  # true IMU position (GPS), WGS84 deg
    "gt_lon_deg",
    "gt_yaw_deg",
    "gafe_ms",  # per-frame share of the batch's GaFE time
    "lm_ms",  # per-frame share of the batch's LM time
    "east_m",  # final error in the map frame: estimate - truth of the IMU position, east (m)
    "north_m",  # north (m)
    "gt_heading_deg",  # true camera heading, deg, 0 = east, counter-clockwise
    "quality",  # fix quality in [0, 1] (search peak mass; 1 in the paper's mode)
    "cost",  # final weighted LM cost
    "search_ms",  # per-frame share of the batch's search time
    "peak_mass",  # search probability mass around its best peak (quality feature)
    "cost_mean",  # final LM cost per valid point (quality feature)
)
"""The columns of ``per_frame.csv``, in order."""

_TEXT_COLUMNS = frozenset({"frame_id"})
_INT_COLUMNS = frozenset({"index", "failed"})


def per_frame_csv(records: Sequence[dict[str, Any]]) -> str:
    """The ``per_frame.csv`` text: header :data:`CSV_COLUMNS`, one row per record (None as an
    empty cell)."""
    return csv_text(CSV_COLUMNS, ([r[c] for c in CSV_COLUMNS] for r in records))


def read_per_frame_csv(path: str | Path) -> list[dict[str, Any]]:
    """Parse a ``per_frame.csv`` back into records (numbers as float/int, "" as None)."""
    out = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            rec: dict[str, Any] = {}
            for k, v in row.items():
                if k in _TEXT_COLUMNS:
                    rec[k] = v
                elif v == "":
                    rec[k] = None
                elif k in _INT_COLUMNS:
                    rec[k] = int(v)
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out


def read_run(run_dir: str | Path, need: Sequence[str] = ()) -> list[dict[str, Any]]:
    """The per-frame records of an ``evaluate`` output folder; :class:`DataError` naming the
    file when it is missing or lacks a column of ``need`` (written by an older version), or
    naming the ``INCOMPLETE`` marker of an evaluation that did not finish writing."""
    refuse_incomplete(run_dir)
    path = Path(run_dir) / "per_frame.csv"
    if not path.is_file():
        raise DataError(f"{path}: not found (expected an `sibcl-fg evaluate` output folder)")
    rows = read_per_frame_csv(path)
    missing = [c for c in need if rows and rows[0].get(c) is None]
    if missing:
        raise DataError(f"{path}: no {' / '.join(missing)} column (an older version wrote it)")
    return rows


__all__ = ["CSV_COLUMNS", "per_frame_csv", "read_per_frame_csv", "read_run"]
