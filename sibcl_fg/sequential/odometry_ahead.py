"""KISS-ICP in a second process, ahead of the fixes.

The odometry of a drive does not depend on the satellite fixes, and KISS-ICP holds the GIL
while it registers (a thread would not overlap it with the network), so
:class:`OdometryAhead` registers the scans of the drive in a child process, in the frames'
order, while the main process computes the fixes: on two cores the ~160 ms a scan of
KISS-ICP hide behind the network and the solver. The child loads each frame with the same
:class:`~sibcl_fg.data.kitti.KittiSequence` selection and registers it exactly as the serial
path does (:func:`register_frame`), so both give the same poses; a frame it cannot load is
reported as skipped, as the main process's own load of it fails.

The child is forked (Linux; spawned elsewhere), so it starts at once; it uses numpy and
KISS-ICP only, never torch.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.data.kitti import KittiSequence, SequenceFrame
from sibcl_fg.errors import DataError
from sibcl_fg.odometry.kiss import KissConfig, KissOdometry, oxts_motion_velo

log = logging.getLogger(__name__)

POLL_S = 1.0
"""s between checks that the child is still alive while the main process waits for it."""


@dataclass(frozen=True)
class DriveSelection:
    """The frames of one drive as :class:`KittiSequence` selects them (picklable)."""

    raw: Path  # the raw_data folder
    date: str  # <date>
    drive: str  # NNNN
    start: int
    stop: int | None
    step: int
    verify_images: str

    def open(self) -> KittiSequence:
        return KittiSequence(self.raw, self.date, self.drive, start=self.start, stop=self.stop,
                             step=self.step, verify_images=self.verify_images)  # fmt: skip


def register_frame(
    kiss: KissOdometry, fr: SequenceFrame, T_velo2imu: np.ndarray, seed_from_oxts: bool
) -> np.ndarray:
    """KISS-ICP's pose T_velo2odom (4, 4) of the frame's scan; the first scan starts the
    constant-velocity model at the frame's OXTS velocity (``seed_from_oxts``)."""
    if kiss.n_registered == 0 and seed_from_oxts and fr.oxts is not None:
        motion = oxts_motion_velo(fr.oxts, T_velo2imu)
        if np.isfinite(motion).all():
            kiss.seed_motion(motion)
    return kiss.register(fr.points[:, :3], fr.time_frac)


def _child(
    sel: DriveSelection,
    kiss_cfg: KissConfig,
    T_velo2imu: np.ndarray,
    seed_from_oxts: bool,
    out: Any,
    stop: Any,
) -> None:
    """The child: ``(index, T or None, error or None, seconds)`` per frame, then
    ``(None, None, None, 0)``; ``(-1, None, (one line, traceback), 0)`` when it fails."""
    try:
        seq = sel.open()
        kiss = KissOdometry(kiss_cfg)
        for index in seq.indices:
            if stop.is_set():
                return
            t0 = time.perf_counter()
            try:
                fr = seq.load(index)
            except DataError as err:
                out.put((index, None, str(err), time.perf_counter() - t0))
                continue
            T = register_frame(kiss, fr, T_velo2imu, seed_from_oxts)
            out.put((index, T, None, time.perf_counter() - t0))
        out.put((None, None, None, 0.0))
    except Exception as err:  # reported to the parent, which raises
        line = f"{type(err).__name__}: {err}".splitlines()[0]
        out.put((-1, None, (line, traceback.format_exc(limit=5)), 0.0))


class OdometryAhead:
    """The poses of a drive's scans from a child process (module docstring).

    ``pose(index)`` blocks until the child has registered frame ``index`` and returns its
    T_velo2odom, or None when the child could not load it; results of frames before it
    that were never asked for (frames the main process skipped) are dropped. ``close()``
    stops the child (also as a context manager); ``busy_s`` sums the child's seconds."""

    def __init__(
        self, sel: DriveSelection, kiss_cfg: KissConfig, T_velo2imu: np.ndarray,
        seed_from_oxts: bool,
    ) -> None:  # fmt: skip
        methods = mp.get_all_start_methods()
        ctx = mp.get_context("fork" if "fork" in methods else "spawn")
        self._q = ctx.Queue()
        self._stop = ctx.Event()
        self._proc = ctx.Process(
            target=_child, name="sibcl-fg-odometry", daemon=True,
            args=(sel, kiss_cfg, np.asarray(T_velo2imu, np.float64), seed_from_oxts,
                  self._q, self._stop),
        )  # fmt: skip
        self._proc.start()
        self._done = False
        self.busy_s = 0.0
        self.dropped: list[int] = []  # registered by the child, never asked for

    def pose(self, index: int) -> np.ndarray | None:
        """T_velo2odom of frame ``index`` (None: the child could not load it). Raises
        RuntimeError when the child failed, died, or went past the frame without it."""
        while True:
            got, T, err, sec = self._next(index)
            self.busy_s += sec
            if got == index:
                if err is not None:
                    log.warning("odometry process: frame %d not registered: %s", index, err)
                return T
            if T is not None:
                self.dropped.append(int(got))

    def _next(self, index: int) -> tuple[Any, Any, Any, float]:
        while True:
            if self._done:
                raise RuntimeError(f"odometry process: frame {index} is not in its drive")
            try:
                item = self._q.get(timeout=POLL_S)
            except queue.Empty:
                if not self._proc.is_alive() and self._q.empty():
                    raise RuntimeError(
                        f"odometry process died (exit code {self._proc.exitcode}) before "
                        f"frame {index}"
                    ) from None
                continue
            if item[0] is None:
                self._done = True
                continue
            if item[0] == -1:
                line, tb = item[2]
                log.debug("odometry process: %s", tb)
                raise RuntimeError(f"odometry process failed: {line}")
            return item

    def close(self) -> None:
        """Stop the child and wait for it (terminated after 5 s)."""
        self._stop.set()
        # drain, so that a child blocked on a full pipe can see the stop
        try:
            while True:
                self._q.get_nowait()
        except (queue.Empty, OSError, ValueError):
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5)
        self._q.close()

    def __enter__(self) -> OdometryAhead:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DriveSelection", "OdometryAhead", "register_frame"]
