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

LATEST = "latest"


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


__all__ = ["LATEST", "timestamped_dir", "update_latest"]
