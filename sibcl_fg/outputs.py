"""Output folders of the commands: ``outputs/<command>/<timestamp>/`` and a ``latest`` link.

:func:`timestamped_dir` creates a new run folder named by the local time
(``YYYYmmdd-HHMMSS``, ``-1``, ``-2``... when two runs start in the same second);
:func:`update_latest` points ``<base>/latest`` at it atomically (a relative symbolic link
made under a temporary name, then renamed over the old one), so a reader never sees a missing
or half-made link.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)


class OutputError(ValueError):
    """An output folder that cannot be written as asked (it holds another run, ...)."""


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
        from sibcl_fg.data.oxts import DataError

        raise DataError(
            f"{marker}: the folder was not completely written (a killed or failed run); "
            "generate it again"
        )


__all__ = [
    "INCOMPLETE",
    "LATEST",
    "OutputError",
    "mark_complete",
    "mark_incomplete",
    "refuse_incomplete",
    "timestamped_dir",
    "update_latest",
]
