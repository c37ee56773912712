"""Trajectory files as read by evo: KITTI (12 numbers a line) and TUM (``t x y z qx qy qz qw``).

Poses are ``T_world_cam`` (N, 4, 4): the pose of the tracked frame in a world frame,
translations in metres.

* :func:`write_kitti` / :func:`read_kitti`: the row-major 3x4 ``[R | t]`` per line;
  :func:`write_tum` / :func:`read_tum`: time, position and unit quaternion per line;
  :func:`detect_format` / :func:`read_trajectory`: the format by the column count.
* rotations: :func:`rotation_to_quat` (xyzw, w >= 0) and :func:`quat_to_rotation`.

A malformed file raises :class:`~sibcl_fg.errors.DataError` naming the file and the line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.io import atomic_write_text

_FMT_COLUMNS = {"kitti": 12, "tum": 8}


# --------------------------------------------------------------------------- helpers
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


__all__ = [
    "detect_format",
    "quat_to_rotation",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "rotation_to_quat",
    "write_kitti",
    "write_tum",
]
