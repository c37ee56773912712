"""The ``frames.csv`` schema of a ``sibcl-fg smooth`` run: its columns and its reader.

One row per processed frame of the drive: the truth, the prior of the refinement, the SIBCL
fix (pose, solver covariance, status), the estimate and its covariance, the errors of each
(lateral / longitudinal m, yaw deg in the truth's axes) and the online estimate of an offline
run. Positions are (east, north) m in the drive's local metric frame, whose origin is in the
run's ``summary.json``. The writer is :mod:`sibcl_fg.sequential.records`; readers (the run
reports of :mod:`sibcl_fg.eval.runs`, ``sibcl-fg calibrate``) use :func:`read_frames_csv`.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError

FRAMES_COLUMNS = (
    "frame", "index", "timestamp", "dist_m",
    "gt_east_m", "gt_north_m", "gt_yaw_deg",
    "prior_east_m", "prior_north_m", "prior_yaw_deg",
    "fix_east_m", "fix_north_m", "fix_yaw_deg", "fix_sigma_east_m", "fix_sigma_north_m",
    "fix_sigma_yaw_deg", "fix_status", "fix_mahalanobis2",
    "fix_cov_ee", "fix_cov_en", "fix_cov_ey", "fix_cov_nn", "fix_cov_ny", "fix_cov_yy",
    "est_east_m", "est_north_m", "est_yaw_deg",
    "cov_ee", "cov_en", "cov_nn", "cov_yy",
    "err_lateral_m", "err_longitudinal_m", "err_yaw_deg",
    "prior_err_lateral_m", "prior_err_longitudinal_m", "prior_err_yaw_deg",
    "fix_err_lateral_m", "fix_err_longitudinal_m", "fix_err_yaw_deg",
    "online_east_m", "online_north_m", "online_yaw_deg",
    "online_err_lateral_m", "online_err_longitudinal_m", "online_err_yaw_deg",
    "fix_outlier",
)  # fmt: skip
"""Columns of ``frames.csv`` (local metric frame of the drive; ``summary.json`` has its origin)."""

ANCHOR_COLUMNS = (
    "anchor_east_m", "anchor_north_m", "anchor_yaw_deg",
    "anchor_err_lateral_m", "anchor_err_longitudinal_m", "anchor_err_yaw_deg",
    "anchor_mahalanobis2", "relocalized", "fix_hypothesis",
)  # fmt: skip
"""Columns written since the anchor fixes (the anchor of the frame, its Mahalanobis^2 to the
online prediction, whether the online smoother restarted at it, the candidate the online
fusion used): read when present, NaN otherwise, so older tables still read."""

WRITTEN_COLUMNS = FRAMES_COLUMNS + ANCHOR_COLUMNS
"""The columns ``frames.csv`` is written with, in order."""

TEXT_COLUMNS = ("frame", "fix_status")
"""The columns read as strings; every other one is a number (an empty cell reads as NaN)."""


def _read_rows(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """The header and the ``(line number, cells)`` rows of a CSV file; ``DataError`` naming the
    file for one that cannot be read, is not UTF-8 text or is not CSV."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not a text file (not UTF-8 at byte {err.start})") from None
    if "\0" in text:  # the csv module reads NUL bytes as text
        raise DataError(f"{path}: not a text file (a NUL byte at offset {text.index(chr(0))})")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, [])
        rows = [(reader.line_num, cells) for cells in reader if cells]
    except csv.Error as err:  # an unterminated quote
        raise DataError(f"{path}: not a CSV table (line {reader.line_num}: {err})") from None
    return header, rows


def read_frames_csv(path: str | Path) -> dict[str, np.ndarray]:
    """``frames.csv`` of a run as columns (floats; ``frame`` and ``fix_status`` as strings).

    Raises ``DataError`` naming the file (and the line and column where it applies) for a
    file that is not UTF-8 text, lacks a column of :data:`FRAMES_COLUMNS`, has a row with
    another number of cells than the header (a table cut mid-row by a killed writer) or a cell
    that is not a number. The :data:`ANCHOR_COLUMNS` are read when present (NaN otherwise)."""
    path = Path(path)
    header, rows = _read_rows(path)
    if not header:
        raise DataError(f"{path}: empty file (no header line)")
    missing = [c for c in FRAMES_COLUMNS if c not in header]
    if missing:
        raise DataError(
            f"{path}: not a frames.csv of sibcl-fg smooth (missing columns {missing[:4]}"
            + (f" and {len(missing) - 4} more)" if len(missing) > 4 else ")")
        )
    if not rows:
        raise DataError(f"{path}: no frames")
    for line, cells in rows:
        if len(cells) != len(header):
            raise DataError(
                f"{path}: line {line} has {len(cells)} fields, the header {len(header)} "
                "(a row cut short: the run was killed while writing?)"
            )
    pos = {c: header.index(c) for c in WRITTEN_COLUMNS if c in header}
    out: dict[str, np.ndarray] = {}
    for c in WRITTEN_COLUMNS:
        if c not in pos:
            out[c] = np.full(len(rows), np.nan)
            continue
        k = pos[c]
        if c in TEXT_COLUMNS:
            out[c] = np.asarray([cells[k] for _, cells in rows])
            continue
        vals = np.empty(len(rows), np.float64)
        for i, (line, cells) in enumerate(rows):
            v = cells[k]
            try:
                vals[i] = float(v) if v != "" else np.nan
            except ValueError:
                raise DataError(
                    f"{path}: line {line}, column {c}: expected a number, got {v[:40]!r}"
                ) from None
        out[c] = vals
    return out


__all__ = ["ANCHOR_COLUMNS", "FRAMES_COLUMNS", "TEXT_COLUMNS", "WRITTEN_COLUMNS", "read_frames_csv"]
