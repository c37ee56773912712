"""Reading KITTI OXTS logs (`oxts/data/*.txt`, `oxts/timestamps.txt`) with clear errors."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError  # defined in sibcl_fg.errors, still importable from here

N_OXTS_FIELDS = 30


def read_oxts_packet(path: str | Path) -> np.ndarray:
    """One OXTS packet: 30 floats on one line (KITTI `dataformat.txt`)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: OXTS packet file not found")
    text = path.read_text().split()
    try:
        values = np.array([float(v) for v in text], dtype=np.float64)
    except ValueError as err:
        raise DataError(f"{path}: expected {N_OXTS_FIELDS} numbers, got {text[:5]}...") from err
    if values.shape != (N_OXTS_FIELDS,):
        raise DataError(f"{path}: expected {N_OXTS_FIELDS} numbers, got {values.size}")
    return values


def read_oxts_dir(oxts_dir: str | Path) -> np.ndarray:
    """All packets of `<drive>/oxts/data/*.txt` in frame order, as an (N, 30) array."""
    data_dir = Path(oxts_dir) / "data"
    if not data_dir.is_dir():
        raise DataError(f"{data_dir}: OXTS data folder not found")
    files = sorted(data_dir.glob("*.txt"))
    if not files:
        raise DataError(f"{data_dir}: no OXTS packets (*.txt) found")
    return np.stack([read_oxts_packet(f) for f in files])


def parse_timestamp(line: str) -> float:
    """`2011-09-26 13:02:25.964389445` -> POSIX seconds (UTC), keeping the nanoseconds."""
    line = line.strip()
    date_part, _, frac = line.partition(".")
    base = _dt.datetime.strptime(date_part, "%Y-%m-%d %H:%M:%S").replace(tzinfo=_dt.timezone.utc)
    nanos = int((frac + "000000000")[:9]) if frac else 0
    return base.timestamp() + nanos * 1e-9


def read_timestamps(path: str | Path) -> np.ndarray:
    """A KITTI `timestamps.txt` as float64 POSIX seconds, one per line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: timestamps file not found")
    out = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            out.append(parse_timestamp(line))
        except ValueError as err:
            raise DataError(
                f"{path}:{i + 1}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {line!r}"
            ) from err
    return np.asarray(out, dtype=np.float64)
