"""File writing, one home: atomic writes that honour the umask, run folders, completeness markers
and the one CSV writer of result tables.

:func:`atomic_write_file` writes a temporary file beside the target and renames it over the
target, so a reader never sees half a file and a killed writer leaves no half file (its
temporary file is removed by the next save, :func:`clean_stale_temps`). Files get the mode the
umask gives a new file (0644 under umask 022), not ``tempfile``'s 0600: worlds, models and
results are shared between people. :func:`timestamped_dir` makes a new run folder named by the
local time and :func:`update_latest` points ``<base>/latest`` at it atomically.
:func:`mark_incomplete` / :func:`mark_complete` bracket a writer that fills a folder over
minutes (``synth``); :func:`refuse_incomplete` is called by every reader of such folders.
:func:`write_csv` is the one CSV writer (one float format).
"""

from __future__ import annotations

import csv
import glob
import io
import logging
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from sibcl_fg.errors import DataError

log = logging.getLogger(__name__)

FLOAT_FORMAT = "{:.12g}"
"""Format of floats in every CSV the package writes (``nan`` for a missing value): 12
significant digits keep WGS84 degrees to 1e-10 deg (1e-5 m) and every metre, second and
float32 result exact enough to recompute statistics from the file."""


def _umask() -> int:
    """The process umask (read without changing it where ``/proc`` tells it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return True


def clean_stale_temps(path: str | Path) -> list[Path]:
    """Remove the temporary files ``.<name>.<pid>.<random>.tmp`` beside ``path`` that a killed
    :func:`atomic_write_file` left (their process is gone; one of the running process or of
    another live one is kept), and ``.<name>.<random>.tmp`` of older versions; returns them."""
    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
    except OSError:
        return removed
    for tmp in candidates:
        rest = tmp.name[len(path.name) + 2 : -len(".tmp")]
        pid, sep, _ = rest.partition(".")
        if sep and pid.isdigit() and (int(pid) == os.getpid() or _pid_alive(int(pid))):
            continue
        try:
            tmp.unlink()
        except OSError:
            continue
        log.info("removed %s (left by a killed save)", tmp)
        removed.append(tmp)
    return removed


def atomic_write_file(
    path: str | Path, write: Callable[[str], Any], clean_stale: bool = False
) -> Path:
    """Call ``write(tmp)`` to write a temporary file beside ``path``, then rename it over
    ``path``. The file gets the mode the umask gives a new file (0644 under umask 022), not
    ``tempfile``'s 0600. ``clean_stale``: first remove the temporary files of
    killed writers of ``path`` (:func:`clean_stale_temps`). An ``OSError`` (a full disk, no
    permission) is raised again naming ``path``; the temporary file never stays."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if clean_stale:
        clean_stale_temps(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                               dir=path.parent)  # fmt: skip
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
        finally:
            os.close(fd)
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        if err.errno is None:
            raise
        raise OSError(err.errno, f"{err.strerror or err} (writing {path})", str(path)) from err
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(
    path: str | Path, data: bytes | memoryview, clean_stale: bool = False
) -> Path:
    """Write bytes (or a buffer's, not copied) to a temporary file beside `path`, then rename
    it over `path` (:func:`atomic_write_file`)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    return atomic_write_file(path, write, clean_stale=clean_stale)


def atomic_write_text(path: str | Path, text: str, clean_stale: bool = False) -> Path:
    """Write text (UTF-8) to a temporary file beside `path`, then rename it over `path`."""
    return atomic_write_bytes(path, text.encode("utf-8"), clean_stale=clean_stale)


LATEST = "latest"
INCOMPLETE = "INCOMPLETE"
"""Marker file of a folder still being written (``synth``): written first, removed last."""


def timestamped_dir(base: str | Path, stamp: str | None = None) -> Path:
    """Create and return a new folder ``base/<stamp>`` (default: the local time)."""
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    stamp = stamp or time.strftime("%Y%m%d-%H%M%S")
    for k in range(1000):
        path = base / (stamp if k == 0 else f"{stamp}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"{base}: no free run folder name for {stamp}")


def update_latest(base: str | Path, target: str | Path) -> Path | None:
    """Point ``base/latest`` at ``target`` (a folder inside ``base``) with a relative link,
    replaced atomically; returns the link, or None (with a warning) where that is not
    possible (no symbolic links on the file system, ``latest`` is a real folder)."""
    base, target = Path(base), Path(target)
    link = base / LATEST
    tmp = base / f".{LATEST}.{os.getpid()}.tmp"
    try:
        tmp.unlink(missing_ok=True)
        inside = target.parent.resolve() == base.resolve()
        os.symlink(target.name if inside else target.resolve(), tmp)
        os.replace(tmp, link)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        log.warning("could not point %s at %s (%s)", link, target, err)
        return None
    return link


def mark_incomplete(folder: str | Path, what: str) -> Path:
    """Create ``folder`` if needed and put the :data:`INCOMPLETE` marker into it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / INCOMPLETE
    marker.write_text(f"{what} did not finish writing this folder; do not use it\n")
    return marker


def mark_complete(folder: str | Path) -> None:
    """Remove the :data:`INCOMPLETE` marker of ``folder`` (the last step of a writer)."""
    (Path(folder) / INCOMPLETE).unlink(missing_ok=True)


def refuse_incomplete(folder: str | Path) -> None:
    """Raise ``DataError`` naming the marker when ``folder`` holds :data:`INCOMPLETE`."""
    marker = Path(folder) / INCOMPLETE
    if marker.exists():
        raise DataError(
            f"{marker}: the folder was not completely written (a killed or failed run); "
            "generate it again"
        )


def format_cell(value: Any) -> str:
    """A CSV cell: floats with :data:`FLOAT_FORMAT` (``nan`` / ``inf`` spelled out), None as
    an empty cell, anything else with ``str``."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float) or type(value).__name__ in ("float32", "float64", "float16"):
        v = float(value)
        return "nan" if v != v else FLOAT_FORMAT.format(v)
    return str(value)


def csv_text(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """The text of a CSV table: one header line, then one line a row (:func:`format_cell`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(header))
    n = len(header)
    for k, row in enumerate(rows):
        row = list(row)
        if len(row) != n:
            raise ValueError(f"CSV row {k} has {len(row)} cells, the header {n}")
        w.writerow([format_cell(v) for v in row])
    return buf.getvalue()


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> Path:
    """Write a CSV table atomically (:func:`csv_text`, :func:`atomic_write_text`)."""
    return atomic_write_text(path, csv_text(header, rows), clean_stale=True)


__all__ = [
    "FLOAT_FORMAT",
    "INCOMPLETE",
    "LATEST",
    "atomic_write_bytes",
    "atomic_write_file",
    "atomic_write_text",
    "clean_stale_temps",
    "csv_text",
    "format_cell",
    "mark_complete",
    "mark_incomplete",
    "refuse_incomplete",
    "timestamped_dir",
    "update_latest",
    "write_csv",
]
