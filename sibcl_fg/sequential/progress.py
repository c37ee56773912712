"""The progress of a long ``sibcl-fg smooth`` run, saved so that a killed run resumes.

Every ``checkpoint_every_frames`` frames the run writes ``OUT/progress.npz`` atomically: the
records of the frames done so far (truth, prior, fix, decision, estimate), the odometry steps
between them, the frames skipped, the counters and timings, and the resolved config (JSON).
``--resume`` reloads it when the config is the same (:func:`check_same_config`; the keys in
:data:`IGNORED_KEYS` do not change the result and may differ). The run removes the file when
it completes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.config import changed_keys, to_dict
from sibcl_fg.errors import ConfigError, DataError
from sibcl_fg.io import atomic_write_file

from .records import FrameRecord

PROGRESS_FILE = "progress.npz"
"""Name of the progress file in the run folder."""
PROGRESS_VERSION = 1
"""Layout version of the progress file."""
IGNORED_KEYS = ("progress", "checkpoint_every_frames")
"""Config keys that do not change a run's result: a resumed run may set them differently."""

_CONVERT = {"int": int, "str": str, "float": float, "bool": bool}


@dataclass
class Progress:
    """What a run has done so far: enough to go on with the next frame."""

    config: dict[str, Any]  # the resolved config (plain data)
    records: list[FrameRecord] = field(default_factory=list)
    deltas: list[np.ndarray | None] = field(default_factory=list)  # odometry k-1 -> k
    dts: list[float] = field(default_factory=list)  # s, k-1 -> k
    done: int = 0  # frames of the selection handled (processed or skipped)
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (index, reason)
    prev_ok: bool = True  # False after a skipped frame: the next step is bridged
    t_first: float | None = None  # s, timestamp of the first frame
    n_bridged: int = 0
    timing: dict[str, float] = field(default_factory=dict)  # s per stage
    sat_cache: dict[str, int] = field(default_factory=dict)  # windows computed, hits


def plain_config(cfg: Any) -> dict[str, Any]:
    """A config as JSON-ready plain data (paths as strings, tuples as lists)."""
    return json.loads(json.dumps(to_dict(cfg)))


_RAGGED = ("alternatives", "alternatives_cov", "alternatives_logit")
"""Record fields with a per-frame length (saved padded with NaN rows)."""
_VOLUMES = ("anchor_volume",)
"""Record fields kept by some frames only, of one shape in a run (saved NaN-filled where
missing, read back empty)."""


def _pack_records(records: list[FrameRecord]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for f in fields(FrameRecord):
        values = [getattr(r, f.name) for r in records]
        if f.name == "prior_cov":
            out["prior_cov_given"] = np.array([v is not None for v in values], bool)
            values = [np.full((3, 3), np.nan) if v is None else v for v in values]
        if f.name in _RAGGED:  # a different number of alternatives per frame: NaN-padded
            k = max([len(v) for v in values] + [0])
            values = [np.concatenate([v, np.full((k - len(v), *v.shape[1:]), np.nan)])
                      for v in values]  # fmt: skip
        if f.name in _VOLUMES:
            shape = next((v.shape for v in values if v.size), (0, 0, 0))
            values = [v if v.size else np.full(shape, np.nan, np.float32) for v in values]
        out[f"record.{f.name}"] = np.array(values)
    return out


def _unpack_records(z: Any) -> list[FrameRecord]:
    n = len(z["record.index"])
    records = []
    for k in range(n):
        kw: dict[str, Any] = {}
        for f in fields(FrameRecord):
            if f"record.{f.name}" not in z:  # a field newer than the progress: its default
                continue
            value = z[f"record.{f.name}"][k]
            convert = _CONVERT.get(str(f.type))
            kw[f.name] = convert(value) if convert else np.array(value, np.float64)
            if f.name in _VOLUMES and not np.isfinite(value).any():
                kw[f.name] = np.zeros((0, 0, 0), np.float32)
            if f.name in _RAGGED and len(value):  # drop the NaN padding rows
                kw[f.name] = kw[f.name][np.isfinite(kw[f.name]).reshape(len(value), -1).all(-1)]
        if not z["prior_cov_given"][k]:
            kw["prior_cov"] = None
        if "record.restarted_by" not in z and "record.relocalized" in z:  # older progress
            kw["restarted_by"] = "anchors" if z["record.relocalized"][k] else ""
        records.append(FrameRecord(**kw))
    return records


def save_progress(path: str | Path, p: Progress) -> Path:
    """Write ``p`` to ``path`` atomically (a killed save leaves the earlier file)."""
    deltas = np.array([np.full(3, np.nan) if d is None else d for d in p.deltas]).reshape(-1, 3)
    arrays = {
        "version": np.array(PROGRESS_VERSION),
        "config": np.array(json.dumps(p.config)),
        **_pack_records(p.records),
        "deltas": deltas,
        "delta_given": np.array([d is not None for d in p.deltas], bool),
        "dts": np.array(p.dts, np.float64),
        "done": np.array(p.done),
        "skipped_index": np.array([i for i, _ in p.skipped], np.int64),
        "skipped_reason": np.array([r for _, r in p.skipped], str),
        "prev_ok": np.array(p.prev_ok),
        "t_first": np.array(np.nan if p.t_first is None else p.t_first),
        "n_bridged": np.array(p.n_bridged),
        "timing": np.array(json.dumps(p.timing)),
        "sat_cache": np.array(json.dumps(p.sat_cache)),
    }

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    return atomic_write_file(path, write, clean_stale=True)


def load_progress(path: str | Path) -> Progress:
    """The progress saved in ``path``; ``DataError`` naming the file when it is unreadable."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            z = dict(npz)
        version = int(z["version"])
    except (OSError, ValueError, KeyError) as err:
        raise DataError(f"{path}: not a readable progress file of sibcl-fg smooth ({err})") from err
    if version != PROGRESS_VERSION:
        raise DataError(f"{path}: progress file version {version}, expected {PROGRESS_VERSION}")
    given = z["delta_given"]
    t_first = float(z["t_first"])
    skipped = zip(z["skipped_index"], z["skipped_reason"], strict=True)
    return Progress(
        config=json.loads(str(z["config"])),
        records=_unpack_records(z),
        deltas=[np.array(d) if g else None for d, g in zip(z["deltas"], given, strict=True)],
        dts=[float(v) for v in z["dts"]],
        done=int(z["done"]),
        skipped=[(int(i), str(r)) for i, r in skipped],
        prev_ok=bool(z["prev_ok"]),
        t_first=None if math.isnan(t_first) else t_first,
        n_bridged=int(z["n_bridged"]),
        timing=json.loads(str(z["timing"])),
        sat_cache=json.loads(str(z["sat_cache"])),
    )


def config_differences(
    saved: dict[str, Any], given: dict[str, Any], ignore: tuple[str, ...] = IGNORED_KEYS
) -> list[str]:
    """``"key (saved -> given)"`` for every dotted key whose value differs, outside ``ignore``."""
    return [f"{k} ({was!r} -> {now!r})" for k, was, now in changed_keys(saved, given, ignore)]


def check_same_config(path: str | Path, saved: dict[str, Any], given: dict[str, Any]) -> None:
    """Raise a one-line ``ConfigError`` naming the keys in which ``given`` differs from the
    config the progress in ``path`` was made with."""
    diffs = config_differences(saved, given)
    if diffs:
        raise ConfigError(
            f"{path}: cannot resume with another config; it differs in {', '.join(diffs)} "
            "(run with the interrupted run's settings, or without --resume to start over)"
        )


__all__ = [
    "IGNORED_KEYS",
    "PROGRESS_FILE",
    "Progress",
    "check_same_config",
    "config_differences",
    "load_progress",
    "plain_config",
    "save_progress",
]
