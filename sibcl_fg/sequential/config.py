"""What ``sibcl-fg smooth`` runs: :class:`SmoothConfig` and its loader.

Defaults <- a YAML file <- the command's options <- ``key=value`` overrides, through the one
loader :func:`sibcl_fg.config.load_config` (strict keys, typed values, range checks naming the
dotted key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sibcl_fg.config import (
    ConfigError,
    check_nested_range,
    check_range,
    load_config,
    to_dict,
)
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.fusion.config import FusionConfig
from sibcl_fg.odometry.kiss import KissConfig
from sibcl_fg.runtime import check_device

from .modes import MODES

SAT_ZOOM_RANGE = (10, 23)
"""Slippy-map zooms of ``sat_zoom``: from 10 (~150 m/px at scale 1, a crop then spans tens of
km and shows nothing the model can match) to 23, the deepest any tile server serves."""
MAX_SAT_WINDOW_PX = 16384
"""px, the widest cached feature window (a 16384 px RGB window alone is 800 MB)."""


def _default_sample() -> SampleConfig:
    return SampleConfig(image_size=(624, 192))


@dataclass
class SmoothConfig:
    """What ``sibcl-fg smooth`` runs; every field can be set as ``key=value``."""

    mode: str = "offline"  # odometry | single | online | offline (sequential.modes)
    root: Path = Path("data")  # the dataset root: raw_data/<date>/<drive>/ and the tiles
    drive: str = ""  # <date>_drive_<NNNN>_sync
    checkpoint: str = ""  # the SIBCL model ("" = the bundled default)
    model: dict[str, Any] = field(default_factory=dict)  # overrides of the checkpoint's model
    sample: SampleConfig = field(default_factory=_default_sample)  # image px, points, crop px
    kiss: KissConfig = field(default_factory=KissConfig)
    # register the scans in a second process, ahead of the fixes (same poses; on 2 cores
    # KISS-ICP's time hides behind the network's): false registers them in this process
    odometry_process: bool = True
    # torch threads of the main process (0: the cores less one while the odometry process
    # runs, else all; on 2 cores 1 thread ran 3.8 frames/s against 2.4 with 2, which fought
    # KISS-ICP's process for the cores)
    torch_threads: int = 0
    fusion: FusionConfig = field(default_factory=FusionConfig)
    sat_tiles: str = "tiles"  # XYZ tile folder (relative to root, or absolute)
    sat_zoom: int = 18  # slippy-map zoom of the tiles
    sat_scale: int = 2  # tile scale (512 px tiles)
    sat_window_px: int = 768  # px, side of a cached satellite feature window
    sat_window_step_px: int = 256  # px, grid of the cached windows
    sat_cache_windows: int = 4  # windows kept
    start: int = 0  # first frame index
    stop: int | None = None  # one past the last frame index (None: the whole drive)
    step: int = 1  # frame step
    # s after frame 0, [[t0, t1], ...]: windows without any fix (a simulated outage)
    outages_s: list[list[float]] = field(default_factory=list)
    # simulated gross outliers (robustness tests): this fraction of the fixes is moved by a
    # random 5-30 m (fix_outlier_range_m) in a random direction, seeded per frame
    fix_outlier_fraction: float = 0.0
    fix_outlier_range_m: list[float] = field(default_factory=lambda: [5.0, 30.0])
    # JSON with the fitted "cov_scale" of the fixes (sibcl-fg calibrate); "auto": the
    # checkpoint's <name>_calib.json when it exists; "": none. Multiplies fusion.fix.cov_scale.
    calibration: str = "auto"
    # frames whose points make one fix: the newest and the fix_frames - 1 before it, each
    # frame's points with the ground features of its own image, moved into the newest frame
    # by the KISS-ICP steps (1: single-frame fixes; more needs a mode with odometry)
    fix_frames: int = 1
    # a fix from K frames' points gets its covariance times K (the fixes of consecutive
    # frames share K - 1 frames' points; uninflated, the fusion counts each point K times
    # and follows the fixes' shared biases: K = 5, six validation drives, thirteenth session)
    fix_frames_cov_inflate: bool = True
    # the search's other strong modes go to the fusion as alternative fixes (hypotheses)
    fix_alternatives: bool = True
    # m, smallest half window of a fix's search around the fused prior (3 sigma of its
    # covariance, up to the crop): a wide floor lets a fix refute an overconfident prior
    fix_search_min_m: float = 3.0
    # frames between two anchor fixes (0: none; 10 costs ~10 % more fixes): a fix of the
    # frame from its own coarse prior (the paper's box, ``sample.init``, as a GPS gives it),
    # independent of the fused loop; the batch uses them as the referee of the loop's fixes
    # (fusion.batch.solve_batch), the online pass to restart a refuted loop
    anchor_every_frames: int = 10
    # frames at the start of a drive that each get an anchor (with anchors on): the loop has
    # nothing to stand on yet, and a confident wrong first fix would lock it until the
    # regular anchors refute it (anchor_relocalize_after of them: 30+ frames)
    anchor_warmup_frames: int = 10
    # an anchor from many frames (:mod:`sibcl_fg.sequential.accumulate`): the search volumes
    # of the anchors of the latest N frames (this one included, the odometry unbroken between
    # them) summed on this frame's lattice, the best node refined (a search of
    # fix_search_min_m around it); one frame along a repetitive road rarely tells its true
    # place from the neighbouring modes, frames metres apart do (frames; 0 or 1: the frame's
    # own anchor search alone)
    anchor_accumulate_frames: int = 0
    # online: among the latest 2 N anchors, N that disagree with the estimate (Mahalanobis^2
    # over fusion.fix.gate_chi2) and agree with each other (one rigid correction within
    # anchor_agree_m / anchor_agree_deg), with fewer than half as many agreeing with the
    # estimate, restart the online smoother at them, pooled, with position sigmas of at
    # least anchor_restart_sigma_m (N; 0: never)
    anchor_relocalize_after: int = 3
    anchor_agree_m: float = 3.0  # m
    anchor_agree_deg: float = 5.0  # deg
    # the floor of a restart's position sigmas (anchors of nearby frames may share one error,
    # so their agreement is no proof of precision); the next search spans +-3 sigma and its
    # gate follows, so 3 sigma stays under half the ~10 m period of a repetitive road's
    # modes (3 m let the first fix after a restart take the next block's mode: rural 214)
    anchor_restart_sigma_m: float = 1.5  # m
    # online: no restart at refuting anchors that the loop's own dissent contradicts: when at
    # least anchor_relocalize_after of the latest 2 anchor_every_frames frames had a first fix
    # (the search's strongest mode) outside the gate of its prediction, whether the loop then
    # gated it or used an alternative, the restart must explain those fixes
    # better (Cauchy cost) than the online estimates did (anchors that agree on a wrong
    # place along a repetitive road, while the loop's strongest modes point elsewhere)
    anchor_dissent_check: bool = True
    # online: no restart at refuting anchors either when at least this share of the first
    # fixes of the latest 2 anchor_every_frames frames (at least anchor_every_frames of them)
    # agree with their predictions (Mahalanobis^2 within fusion.fix.gate_chi2): a loop
    # whose strongest modes agree with it frame after frame outweighs three anchors that agree
    # on a repetitive road's neighbouring mode (validation downtown 212, frame 270) (share;
    # 0: off)
    anchor_consensus_veto: float = 0.8
    # online: refuting anchors start a probe instead of restarting at once: each of the next N
    # frames gets a second fix, searched around the anchors' pose (moved by the odometry) in
    # a window as wide as the loop's own, and the online smoother restarts there only when
    # those searches' strongest modes outscore the loop's own fixes of the same frames
    # (search logits, :attr:`FrameRecord.fix_peak_logit`) by anchor_probe_margin on average
    # and on most of the N frames; else the anchors are refused ("probe"). Both places
    # scored on the same images, in place of the dissent and consensus checks (which apply
    # with 0, in the warm-up, with fix_frames > 1, and where the anchors' place lies inside
    # the loop's own search window: that search already chose) (frames; N extra fixes a probe)
    anchor_probe_frames: int = 6
    anchor_probe_margin: float = 1.0  # search logits
    # online: among the latest 2 N frames since the last restart, N whose first fix (the
    # search's strongest mode) disagrees with the prediction (Mahalanobis^2 over
    # fusion.fix.gate_chi2) and agree with each other (one rigid correction within
    # anchor_agree_m / anchor_agree_deg), with fewer than half as many agreeing with the
    # prediction, restart the online smoother at them, pooled, when that is at least
    # anchor_agree_m from the prediction (less is the robust kernels'): a loop that follows
    # alternatives near its wrong estimate while the strongest modes point elsewhere
    # (N frames; 0: never)
    dissent_relocalize_after: int = 10
    # online: every N frames the causal batch (fusion.batch.solve_batch over the latest
    # rebatch_window_frames frames done: every fix weighed, gated ones too, the anchors as
    # referee, refit on the inliers) solves the past again; when its newest pose disagrees
    # with the online estimate (Mahalanobis^2 over fusion.fix.gate_chi2) and explains the
    # fixes and anchors of the latest 2 N frames better (Cauchy cost), the online smoother
    # restarts from it, so an online estimate that gated the right fixes out comes back (0: never)
    rebatch_every_frames: int = 10
    rebatch_window_frames: int = 300  # frames
    # frames between two saves of the progress (OUT/progress.npz) that --resume continues
    # from after a killed run (0: never saved)
    checkpoint_every_frames: int = 200
    device: str = "auto"  # auto | cpu | cuda
    progress: bool = True  # tqdm bar

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        check_range("start", self.start, ge=0)
        check_range("stop", self.stop, ge=0, none_ok=True)
        if self.stop is not None and self.stop <= self.start:
            raise ConfigError(f"stop: must be > start ({self.start}), got {self.stop}")
        check_range("step", self.step, ge=1)
        check_range("torch_threads", self.torch_threads, ge=0, le=1024)
        check_range("fix_outlier_fraction", self.fix_outlier_fraction, ge=0, le=1)
        check_range("checkpoint_every_frames", self.checkpoint_every_frames, ge=0)
        check_range("fix_frames", self.fix_frames, ge=1, le=50)
        check_range("fix_search_min_m", self.fix_search_min_m, gt=0, le=1000)
        check_range("anchor_every_frames", self.anchor_every_frames, ge=0)
        check_range("anchor_warmup_frames", self.anchor_warmup_frames, ge=0, le=100_000)
        check_range("anchor_accumulate_frames", self.anchor_accumulate_frames, ge=0,
                    le=100_000)  # fmt: skip
        check_range("anchor_relocalize_after", self.anchor_relocalize_after, ge=0, le=1000)
        check_range("dissent_relocalize_after", self.dissent_relocalize_after, ge=0, le=1000)
        check_range("anchor_agree_m", self.anchor_agree_m, gt=0, le=1000)
        check_range("anchor_restart_sigma_m", self.anchor_restart_sigma_m, ge=0, le=1000)
        check_range("anchor_consensus_veto", self.anchor_consensus_veto, ge=0, le=1)
        check_range("anchor_probe_frames", self.anchor_probe_frames, ge=0, le=1000)
        check_range("anchor_probe_margin", self.anchor_probe_margin, ge=0, le=1000)
        check_range("anchor_agree_deg", self.anchor_agree_deg, gt=0, le=180)
        check_range("rebatch_every_frames", self.rebatch_every_frames, ge=0, le=100_000)
        check_range("rebatch_window_frames", self.rebatch_window_frames, ge=2, le=100_000)
        if self.fix_frames > 1 and not MODES[self.mode].odometry:
            raise ConfigError(
                f"fix_frames: {self.fix_frames} frames need the odometry between them; mode "
                f"{self.mode!r} has none (use 1)"
            )
        check_nested_range(self.model, "solver.iterations", "model", ge=1)
        check_device(self.device)
        self._check_satellite()
        self._check_simulation()

    def _check_satellite(self) -> None:
        """The tile map and the cached feature windows (px of the tiles' global pixels)."""
        check_range("sat_zoom", self.sat_zoom, ge=SAT_ZOOM_RANGE[0], le=SAT_ZOOM_RANGE[1])
        check_range("sat_scale", self.sat_scale, ge=1, le=4)  # as the KITTI dataset's scale
        check_range("sat_window_px", self.sat_window_px, ge=16, le=MAX_SAT_WINDOW_PX)
        check_range("sat_window_step_px", self.sat_window_step_px, ge=1, le=self.sat_window_px)
        check_range("sat_cache_windows", self.sat_cache_windows, ge=1)
        if self.sat_window_px < self.sample.sat_size_px + self.sat_window_step_px - 1:
            raise ConfigError(
                f"sat_window_px={self.sat_window_px}: must be >= sample.sat_size_px + "
                f"sat_window_step_px - 1 = {self.sample.sat_size_px + self.sat_window_step_px - 1}"
                " so that every crop lies inside one window"
            )

    def _check_simulation(self) -> None:
        """The simulated outages and outliers (robustness experiments)."""
        for i, window in enumerate(self.outages_s):
            ok = len(window) == 2 and all(math.isfinite(t) for t in window)
            if not (ok and 0 <= window[0] < window[1]):
                raise ConfigError(
                    f"outages_s[{i}]: expected [start_s, end_s] with 0 <= start_s < end_s, "
                    f"got {list(window)}"
                )
        rng = list(self.fix_outlier_range_m)
        ok = len(rng) == 2 and all(math.isfinite(v) for v in rng)
        if not (ok and 0 <= rng[0] <= rng[1] and rng[1] > 0):
            raise ConfigError(
                f"fix_outlier_range_m: expected [lo_m, hi_m] with 0 <= lo_m <= hi_m and "
                f"hi_m > 0, got {rng}"
            )


def _as_override(key: str, value: Any) -> str:
    """``key=<value as YAML>``: a command option as one override (YAML reads it back as the
    same value; a mapping deep-merges into the file's like any override)."""
    text = yaml.safe_dump(to_dict(value), default_flow_style=True, width=math.inf, sort_keys=False)
    return f"{key}={text}"


def load_smooth_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), **fields: Any
) -> SmoothConfig:
    """Defaults <- YAML ``path`` <- ``fields`` (the command's options; None: not given) <-
    ``key=value`` overrides. A value that does not fit raises ``ConfigError`` starting with
    ``"<path>: smooth config: "``; an unreadable file or a malformed override with the
    loader's own message."""
    options = [_as_override(k, v) for k, v in fields.items() if v is not None]
    where = f"{path}: " if path is not None else ""
    try:
        return load_config(SmoothConfig, path, [*options, *overrides])
    except ConfigError as err:
        cause = err.__cause__
        if not isinstance(cause, ConfigError):  # the file or an override itself
            raise
        raise ConfigError(f"{where}smooth config: {cause}") from cause
    except TypeError as err:
        raise ConfigError(f"{where}smooth config: {err}") from err


__all__ = ["SmoothConfig", "load_smooth_config"]
