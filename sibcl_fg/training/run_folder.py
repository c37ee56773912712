"""The files of a training run in its output folder, and the guards around them.

A run folder holds :data:`RUN_FILES` (``last.pt``, ``best.pt``, ``log.jsonl``) and
``config.yaml``. :func:`guard_out_dir` refuses to start a new run over an earlier one unless
it is resumed or forced; :func:`truncate_log` drops the log lines an interrupted run wrote after
its last checkpoint, so a resumed log reads as one uninterrupted run; :func:`append_log` adds
one JSON line; :func:`resume_config_changes` lists how a resumed run's config differs from
its checkpoint's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sibcl_fg.config import changed_keys
from sibcl_fg.errors import OutputError
from sibcl_fg.io import atomic_write_text

RUN_FILES = ("last.pt", "best.pt", "log.jsonl")
"""The files of a training run in its output folder."""


def guard_out_dir(out: Path, resume: bool, force: bool) -> list[Path]:
    """The run files already in ``out``; raises ``OutputError`` when there are some and the
    run neither resumes nor is forced (a new run would overwrite or mix with them)."""
    found = [out / name for name in RUN_FILES if (out / name).exists()]
    if found and not resume and not force:
        raise OutputError(
            f"{out}: holds a training run ({', '.join(p.name for p in found)}); "
            "use --resume to continue it, --force to replace it, or another --out"
        )
    return found


RESUME_FREE_KEYS = (
    "max_steps", "epochs", "max_time_s",  # the step budget
    "num_workers", "log_every", "val_every", "checkpoint_every", "device", "val_batch_size",
    "init_weights",  # read by a fresh run only
)  # fmt: skip
"""Top-level keys of a :class:`TrainConfig` a resumed run may change without ``--force``:
the step budget and settings that change neither the model nor the training's arithmetic."""


def resume_config_changes(
    old: dict[str, Any] | None, new: dict[str, Any], defaults: dict[str, Any] | None = None
) -> list[str]:
    """``"key: old -> new"`` for each dotted key whose value differs between the checkpoint's
    plain train config ``old`` and the resumed run's ``new`` (outside :data:`RESUME_FREE_KEYS`);
    [] when ``old`` is None (a checkpoint of an older version, which kept no config). A key the
    checkpoint does not know (added by a later version) counts as its value in ``defaults``."""
    if old is None:
        return []
    return [f"{k}: {was!r} -> {now!r}"
            for k, was, now in changed_keys(old, new, RESUME_FREE_KEYS, defaults)]  # fmt: skip


def truncate_log(path: Path, step: int) -> None:
    """Drop the lines of ``log.jsonl`` after ``step`` (written after the last checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except ValueError:
            continue
    atomic_write_text(path, "".join(f"{line}\n" for line in keep))


def append_log(path: Path, entry: dict[str, Any]) -> None:
    """Append ``entry`` to ``log.jsonl`` as one JSON line."""
    with open(path, "a") as f:
        f.write(json.dumps(entry) + "\n")


__all__ = [
    "RESUME_FREE_KEYS",
    "RUN_FILES",
    "append_log",
    "guard_out_dir",
    "resume_config_changes",
    "truncate_log",
]
