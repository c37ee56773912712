"""The sequential localizer: KISS-ICP odometry + per-frame SIBCL satellite fixes, fused in GTSAM.

:class:`SequentialLocalizer` runs one drive of a KITTI raw layout (the synthetic world writes
it) in one of the modes of :mod:`sibcl_fg.sequential.modes`. Per frame, in order::

    load -> truth -> odometry -> prior -> fix -> fuse    (once at the end: batch, evaluate, write)

* truth: the OXTS pose, used only to score the result;
* odometry: the KISS-ICP step from the previous frame (none after a skipped frame: the fusion
  bridges it with constant velocity);
* prior: where the refinement starts. Frame 0 (every frame without fusion) starts from a prior
  sampled like the paper's (``sample.init``, seeded per frame); later frames from the fused
  estimate of the previous frame composed with the odometry step;
* fix: the SIBCL refinement from the prior (:mod:`sibcl_fg.sequential.fixer`), none inside a
  simulated outage;
* fuse: the fix (pose and the solver's covariance, scaled and floored, :mod:`sibcl_fg.fusion`)
  gated and added as a robust ``PriorFactorPose2`` to iSAM2; every estimate uses only the past;
* batch: Levenberg-Marquardt over the whole graph (odometry, bridges and the fixes the online
  pass used);
* evaluate and write: :mod:`sibcl_fg.sequential.summary`, :mod:`sibcl_fg.sequential.writer`.

Every ``checkpoint_every_frames`` frames the progress is saved (:mod:`sibcl_fg.sequential.
progress`); ``run(out, resume=True)`` goes on from it. The run folder holds the ``INCOMPLETE``
marker (:mod:`sibcl_fg.io`) from its first file until the last one is written.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from sibcl_fg.data.kitti import KittiSequence, SequenceFrame
from sibcl_fg.data.sampling import InitPoseConfig, apply_offset, sample_init_offset
from sibcl_fg.data.satmap import XyzTileMap
from sibcl_fg.errors import ConfigError, DataError
from sibcl_fg.fusion import FixDecision, OnlineSmoother, fix_covariance, solve_batch
from sibcl_fg.fusion.anchors import fix_cost, mahalanobis2, refuting_anchors, restart_pose
from sibcl_fg.fusion.calibration import apply_calibration
from sibcl_fg.fusion.map_bias import offset_regions
from sibcl_fg.fusion.se2 import between, compose, inverse, wrap_rad
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.io import mark_complete, mark_incomplete
from sibcl_fg.odometry.kiss import KissOdometry, planar_deltas
from sibcl_fg.runtime import available_cores, torch_threads

from . import progress as P
from .accumulate import SearchVolume, accumulate
from .config import SmoothConfig
from .fixer import SatelliteFixer, load_model, prior_window_m
from .modes import MODES
from .odometry_ahead import DriveSelection, OdometryAhead, register_frame
from .records import FrameRecord, stack
from .satcache import SatFeatureCache
from .summary import SmoothResult, build_summary
from .writer import write_outputs

log = logging.getLogger(__name__)

STAGES = ("load_s", "odometry_s", "sample_s", "gafe_s", "lm_s", "fusion_s", "batch_s")
"""Stages of ``summary.json["timing_s"]`` (seconds summed over the frames)."""

WEIGHED_STATUSES = ("used", "gate", "unconfirmed", "refuted")
"""Statuses of the fixes the online pass weighed (its gate's choice aside): a batch judges
them all afresh. ``refuted``: the fix of a frame whose anchors refuted the online estimate,
searched around that estimate, so not used by the restarted online pass."""

NO_FIX_STATUSES = ("outage", "no_coverage", "failed")
"""Statuses that say why a frame has no fix; the fusion's decision does not replace them."""


PROBE_DIFF_CLIP = 10.0
"""Search logits: a probe frame's difference (probe minus loop) is clipped to +-this, so that
one frame whose search failed on one side (counted as the clip) cannot outweigh the rest."""


def probe_difference(rec: FrameRecord) -> float:
    """The probe's search logit minus the loop's own at a probe frame, clipped to
    +-:data:`PROBE_DIFF_CLIP` (a side without a fix loses; NaN: neither has one)."""
    probe, loop = rec.probe_peak_logit, rec.fix_peak_logit
    if not rec.has_fix or rec.fix_failed:
        loop = math.nan
    if not (math.isfinite(probe) or math.isfinite(loop)):
        return math.nan
    if not math.isfinite(probe):
        return -PROBE_DIFF_CLIP
    if not math.isfinite(loop):
        return PROBE_DIFF_CLIP
    return float(np.clip(probe - loop, -PROBE_DIFF_CLIP, PROBE_DIFF_CLIP))


@dataclass
class _Probe:
    """A probe of refuting anchors (``SmoothConfig.anchor_probe_frames``): their pose at the
    latest frame, the covariance a restart there gets, the per-frame logit differences."""

    pose: np.ndarray
    cov: np.ndarray
    diffs: list[float] = field(default_factory=list)


def probe_of(records: list[FrameRecord]) -> _Probe | None:
    """The probe still under way after ``records`` (a resumed run's), or None."""
    last = records[-1] if records else None
    if last is None or last.probe_step < 0 or last.relocalized or last.restart_refused:
        return None
    steps = records[len(records) - last.probe_step :] if last.probe_step else []
    return _Probe(last.probe.copy(), last.probe_cov.copy(),
                  [probe_difference(r) for r in steps])  # fmt: skip


def planar_truth(T_imu2enu: np.ndarray) -> np.ndarray:
    """(east, north, yaw) of an IMU pose (4, 4) (yaw = heading of the x axis)."""
    return np.array(
        [T_imu2enu[0, 3], T_imu2enu[1, 3], math.atan2(T_imu2enu[1, 0], T_imu2enu[0, 0])]
    )


def prior_box_covariance(init: InitPoseConfig) -> np.ndarray:
    """Covariance (m^2, rad^2) of a uniform prior box: sigma = half-width / sqrt(3)."""
    s_xy = max(init.lateral_m, init.longitudinal_m) / math.sqrt(3.0)
    s_yaw = math.radians(init.yaw_deg) / math.sqrt(3.0)
    return np.diag([s_xy**2, s_xy**2, s_yaw**2])


def candidates(records: list[FrameRecord]) -> tuple[np.ndarray, np.ndarray, Any]:
    """Each frame's fix candidates for the batch, the one the online pass used first:
    (N, 3) fixes, (N, 3, 3) covariances and the alternatives ((N, K, 3), (N, K, 3, 3),
    NaN-padded; None when no frame has any)."""
    n = len(records)
    k = max(len(r.alternatives) for r in records)
    fix, cov = stack(records, "fix").copy(), stack(records, "fix_cov").copy()
    if k == 0:
        return fix, cov, None
    alt = np.full((n, k, 3), np.nan)
    alt_cov = np.broadcast_to(np.eye(3), (n, k, 3, 3)).copy()
    for i, r in enumerate(records):
        m = len(r.alternatives)
        alt[i, :m], alt_cov[i, :m] = r.alternatives, r.alternatives_cov
        h = r.hypothesis
        if 0 < h <= m:  # the online choice first: the batch starts from it
            fix[i], alt[i, h - 1] = alt[i, h - 1].copy(), fix[i].copy()
            cov[i], alt_cov[i, h - 1] = alt_cov[i, h - 1].copy(), cov[i].copy()
    return fix, cov, (alt, alt_cov)


def batch_report(res: Any, frame_index: Sequence[int] | None = None) -> dict[str, Any]:
    """What the batch smoother did with the fixes (``summary.json["batch"]``); ``frame_index``:
    the drive's frame index of each record (default: the record's own)."""
    out: dict[str, Any] = {
        "fallback_to_odometry": bool(res.fallback),
        "n_fixes_given": int(res.n_given),
        "n_fixes": res.n_fixes,
        "n_inliers": int(res.inlier.sum()),
        "alternatives_used": int((res.hypothesis > 0).sum()),
        "reassignment_rounds": int(res.rounds),
        "referee": res.referee,
        "n_anchors": int(res.n_anchors),
        "anchor_inliers": int(res.anchor_inliers),
        "anchor_inliers_of_loop": int(res.anchor_inliers_of_loop),
    }
    if res.map_offset is not None:
        out["map_offset_max_m"] = float(np.hypot(*res.map_offset.T).max())
        idx = list(range(len(res.map_offset))) if frame_index is None else list(frame_index)
        out["map_regions"] = [
            {"frames": [int(idx[a]), int(idx[b])], "offset_east_m": float(o[0]),
             "offset_north_m": float(o[1])}
            for a, b, o in offset_regions(res.map_offset)
        ]  # fmt: skip
    return out


@dataclass
class _Odometry:
    """The KISS-ICP pose of the last registered scan and the IMU attitude of its frame."""

    T: np.ndarray | None = None
    roll_pitch: np.ndarray | None = None


@dataclass
class _Drive:
    """The opened drive: its frames, calibration and local frame."""

    seq: KittiSequence
    calib: Any
    frame: Any  # LocalFrame
    date: str


@dataclass
class _Model:
    """The model side of a run with fixes (all None without)."""

    model: Any = None
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    cache: SatFeatureCache | None = None
    fixer: SatelliteFixer | None = None
    calibration: dict[str, Any] | None = None


class SequentialLocalizer:
    """One sequential run (module docstring) of ``cfg`` with ``model`` (default: load
    ``cfg.checkpoint`` or the bundled model; not needed in mode odometry); ``checkpoint_path``:
    the file it came from (recorded, and where ``calibration: auto`` looks for
    ``<name>_calib.json``). ``cfg`` is never changed."""

    def __init__(
        self, cfg: SmoothConfig, model: Any = None, checkpoint_path: str | Path | None = None
    ) -> None:
        self.cfg = cfg
        self.mode = MODES[cfg.mode]
        self.checkpoint = Path(checkpoint_path) if checkpoint_path is not None else None
        self._given_model = model
        self.kiss: KissOdometry | None = None  # KISS-ICP here (odometry_process false) ...
        self.ahead: OdometryAhead | None = None  # ... or in its process (_open)

    # ------------------------------------------------------------------ the contents page
    def run(self, out_dir: str | Path, resume: bool = False) -> dict[str, Any]:
        """Localize every selected frame of the drive, write the outputs into ``out_dir``;
        returns the summary (also ``summary.json``). ``resume``: go on from the progress a
        killed run left in ``out_dir``."""
        with torch_threads(self.torch_threads()):
            try:
                self._open(Path(out_dir), resume)
                for index in self._remaining():
                    fr = self._load(index)
                    if fr is not None:
                        rec = self._truth(fr)
                        delta = self._odometry(fr, rec)
                        self._prior(rec, delta)
                        self._fix(fr, rec)
                        self._fuse(rec)
                        self.state.records.append(rec)
                    self._advance()
            finally:
                self._close_odometry()
            self._batch_smooth()
            result = self._evaluate()
            self._write(result)
        return result.summary

    def torch_threads(self) -> int:
        """The main process's torch threads for this run (``torch_threads``; 0: the cores
        less one while KISS-ICP registers in its own process, else all cores)."""
        if self.cfg.torch_threads:
            return self.cfg.torch_threads
        ahead = self.mode.odometry and self.cfg.odometry_process
        return max(1, available_cores() - (1 if ahead else 0))

    # ------------------------------------------------------------------ opening
    def _open(self, out: Path, resume: bool) -> None:
        self.t_all = time.perf_counter()
        self.out = out
        self.progress_path = out / P.PROGRESS_FILE
        self.state = P.Progress(P.plain_config(self.cfg), timing=dict.fromkeys(STAGES, 0.0))
        self.drive = self._open_drive()
        if self.mode.odometry and self.cfg.odometry_process:  # before the model: it overlaps
            self.ahead = self._start_ahead()
        elif self.mode.odometry:
            self.kiss = KissOdometry(self.cfg.kiss)
        self.run_cfg = self.cfg  # with the fix calibration applied (_open_model)
        self.m = self._open_model()
        self.odo = _Odometry()
        self.prior_cov0 = prior_box_covariance(self.cfg.sample.init)
        self.smoother: OnlineSmoother | None = None
        self._probe: _Probe | None = None
        self._cache_before: dict[str, int] = {}  # satellite window counts before a resume
        if resume and self.progress_path.is_file():
            self._resume()
        elif resume:
            log.info("%s: no progress to resume, starting from the first frame", out)
        elif self.progress_path.is_file():
            log.warning("%s: the progress of an earlier run is discarded (no --resume)", out)
            self.progress_path.unlink()

    def _open_drive(self) -> _Drive:
        cfg = self.cfg
        if "_drive_" not in cfg.drive:
            raise ConfigError(f"drive: expected <date>_drive_<NNNN>_sync, got {cfg.drive!r}")
        date, rest = cfg.drive.split("_drive_", 1)
        root = Path(cfg.root)
        raw = root / "raw_data" if (root / "raw_data").is_dir() else root
        self.selection = DriveSelection(raw, date, rest[:4], cfg.start, cfg.stop, cfg.step,
                                        self.mode.image_check)  # fmt: skip
        seq = self.selection.open()
        if len(seq) < 2:
            raise DataError(
                f"{seq.drive.path}: {len(seq)} frame(s) selected; the sequential localizer "
                "needs >= 2"
            )
        frame = seq.frame
        if frame is None:
            raise DataError(
                f"{seq.drive.path}: no readable OXTS packet (the local frame needs one)"
            )
        return _Drive(seq, seq.drive.calib, frame, date)

    def _start_ahead(self) -> OdometryAhead:
        """The odometry process over the drive's frames (:mod:`.odometry_ahead`)."""
        return OdometryAhead(self.selection, self.cfg.kiss, self.drive.calib.T_velo2imu,
                             self.cfg.kiss.seed_from_oxts)  # fmt: skip

    def _close_odometry(self) -> None:
        """Stop the odometry process (its busy seconds go to the summary's timing)."""
        if self.ahead is None:
            return
        self.ahead.close()
        self.state.timing["odometry_process_s"] = self.ahead.busy_s
        if self.ahead.dropped:
            log.warning("frames %s: registered by the odometry process but skipped here",
                        self.ahead.dropped)  # fmt: skip
        self.ahead = None

    def _open_model(self) -> _Model:
        """The model, the fix calibration, the satellite feature cache and the fixer."""
        if not self.mode.fixes:
            return _Model()
        cfg, model = self.cfg, self._given_model
        if model is None:
            model, self.checkpoint, device = load_model(cfg)
        else:
            device = next(model.parameters()).device
        fusion, calibration = apply_calibration(cfg.fusion, cfg.calibration, self.checkpoint)
        self.run_cfg = dataclasses.replace(cfg, fusion=fusion)
        tiles = XyzTileMap(Path(cfg.root) / cfg.sat_tiles, cfg.sat_zoom, cfg.sat_scale)
        cache = SatFeatureCache(model, tiles, cfg.sat_window_px, cfg.sat_window_step_px, device,
                                cfg.sat_cache_windows)  # fmt: skip
        fixer = SatelliteFixer(self.run_cfg, model, cache, self.drive.calib, self.drive.frame,
                               device, self.state.timing)  # fmt: skip
        return _Model(model, device, cache, fixer, calibration)

    # ------------------------------------------------------------------ per frame
    def _remaining(self) -> Any:
        """The frame indices still to do, with a progress bar."""
        from tqdm import tqdm

        indices = self.drive.seq.indices
        return tqdm(indices[self.state.done :], desc=f"smooth {self.cfg.mode}", unit="frame",
                    initial=self.state.done, total=len(indices),
                    disable=not self.cfg.progress)  # fmt: skip

    def _load(self, index: int) -> SequenceFrame | None:
        """Frame ``index``, or None (recorded, with a warning) when it cannot be read."""
        t0 = time.perf_counter()
        try:
            fr = self.drive.seq.load(index)
        except DataError as err:
            log.warning("skipping frame %d of %s: %s", index, self.drive.seq.drive.name, err)
            self.state.skipped.append((index, str(err)))
            self.state.prev_ok = False
            fr = None
        self.state.timing["load_s"] += time.perf_counter() - t0
        return fr

    def _truth(self, fr: SequenceFrame) -> FrameRecord:
        """The frame's record with its truth (used only to score the result)."""
        assert fr.oxts is not None and fr.T_imu2enu is not None
        if self.state.t_first is None:
            self.state.t_first = fr.timestamp
        return FrameRecord(fr.index, fr.name, fr.timestamp, planar_truth(fr.T_imu2enu),
                           np.asarray(fr.oxts[3:5], np.float64),
                           float(fr.T_imu2enu[2, 3]))  # fmt: skip

    def _key(self, rec: FrameRecord) -> str:
        """The frame's key: seeds its sampled prior and its simulated outlier."""
        return f"{self.drive.date}/{self.cfg.drive}/{rec.name}.png"

    def _odometry(self, fr: SequenceFrame, rec: FrameRecord) -> np.ndarray | None:
        """Register the scan; the planar step from the previous frame (None: no odometry, the
        first frame, or the frame after a skipped one)."""
        if self.kiss is None and self.ahead is None:
            return None
        t0 = time.perf_counter()
        T = self._register(fr)
        delta = None
        if T is not None and self.odo.T is not None and self.state.prev_ok:
            poses, rp = np.stack([self.odo.T, T]), np.stack([self.odo.roll_pitch, rec.roll_pitch])
            delta = planar_deltas(poses, self.drive.calib.T_velo2imu, rp)[0]
        self.odo = _Odometry(T, rec.roll_pitch)
        self.state.prev_ok = T is not None
        self.state.timing["odometry_s"] += time.perf_counter() - t0
        return delta

    def _register(self, fr: SequenceFrame) -> np.ndarray | None:
        """KISS-ICP's pose of the frame's scan, from the odometry process (None when it could
        not load the frame) or registered here; the first scan starts the constant-velocity
        model at the frame's OXTS velocity (``kiss.seed_from_oxts``)."""
        if self.ahead is not None:
            return self.ahead.pose(fr.index)
        assert self.kiss is not None
        return register_frame(self.kiss, fr, self.drive.calib.T_velo2imu,
                              self.cfg.kiss.seed_from_oxts)  # fmt: skip

    def _prior(self, rec: FrameRecord, delta: np.ndarray | None) -> None:
        """Where the refinement starts: the paper's sampled prior box (frame 0, every frame
        without fusion) or the prediction of the fused estimate by the odometry step."""
        s = self.state
        if s.records:
            s.deltas.append(delta)
            s.dts.append(rec.timestamp - s.records[-1].timestamp)
            if delta is None:
                s.n_bridged += 1
        if not s.records or not self.mode.fuse:
            rec.prior = self._box_prior(rec)
            return
        assert self.smoother is not None
        t0 = time.perf_counter()
        restart = self._rebatch()
        if restart is not None:
            rec.restart_pose, rec.restart_cov = restart
            self.smoother = self._restarted(*restart, len(s.records) - 1)
        prior, cov = self.smoother.predict(delta, s.dts[-1])
        s.timing["fusion_s"] += time.perf_counter() - t0
        rec.prior, rec.prior_cov = np.asarray(prior, np.float64), np.asarray(cov, np.float64)

    def _rebatch(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Every ``rebatch_every_frames`` frames: the causal batch over the latest
        ``rebatch_window_frames`` frames done; its pose and world covariance of the newest of
        them when they refute the online estimate (Mahalanobis^2 over the gate, and a lower
        robust cost of the fixes and anchors of the latest 2 ``rebatch_every_frames`` frames
        than the online estimates had), else None."""
        cfg, s = self.cfg, self.state
        n, every = len(s.records), cfg.rebatch_every_frames
        if not every or n < 2 or n % every or self.smoother is None:
            return None
        j0 = max(0, n - cfg.rebatch_window_frames)
        recs = s.records[j0:]
        # the window's first frame: frame 0's coarse prior, or a later frame's online estimate
        # held no tighter than that prior (the window must be free to move it)
        start = recs[0].prior if j0 == 0 else recs[0].est
        res = self._solve(recs, s.deltas[j0 : n - 1], s.dts[j0 : n - 1], start, "last", j0,
                          map_bias=False)  # fmt: skip
        pose, cov = res.poses[-1], res.covs[-1]
        est, est_cov = self.smoother.estimate()
        if not (np.isfinite(pose).all() and np.isfinite(cov).all()):
            return None
        fcfg = self.run_cfg.fusion.fix
        m2 = mahalanobis2(pose, est, est_cov + cov)
        if not m2 > fcfg.gate_chi2:
            return None
        # the batch also weighs old fixes, which may outvote the recent ones: it must explain
        # the fixes and anchors of the latest frames better than the online estimates did
        recent = recs[-min(len(recs), 2 * every) :]
        fixes = np.concatenate([stack(recent, "fix"), stack(recent, "anchor")])
        covs = fix_covariance(np.concatenate([stack(recent, "fix_cov"),
                                              stack(recent, "anchor_cov")]), fcfg)  # fmt: skip
        weighed = np.array([r.status in WEIGHED_STATUSES for r in recent])
        fixes[: len(recent)][~weighed] = np.nan
        poses_batch = np.tile(res.poses[-len(recent) :], (2, 1))
        poses_online = np.tile(stack(recent, "est"), (2, 1))
        cost_batch = fix_cost(poses_batch, fixes, covs, fcfg.robust_k)
        cost_online = fix_cost(poses_online, fixes, covs, fcfg.robust_k)
        if not cost_batch < cost_online:
            return None
        log.info("frame %s: the causal batch refutes the online estimate (%.1f m off, m2 %.0f; "
                 "cost of the recent fixes %.1f against %.1f): restarting it", recs[-1].name,
                 float(np.hypot(*(pose - est)[:2])), m2, cost_batch, cost_online)  # fmt: skip
        return pose.copy(), cov.copy()

    def _restarted(self, pose: np.ndarray, cov: np.ndarray, k: int) -> OnlineSmoother:
        """A new online smoother whose first node (the last frame done, record ``k``) is
        ``pose``."""
        smoother = OnlineSmoother(self.run_cfg.fusion, pose, cov, first_frame=k)
        smoother.correct(None, None)
        return smoother

    def _solve(self, records: list[FrameRecord], deltas: list[np.ndarray | None],
               dts: list[float], start: np.ndarray,
               compute_covariance: bool | Literal["last"] = True,
               first: int = 0, map_bias: bool = True) -> Any:  # fmt: skip
        """:func:`solve_batch` of ``records`` (with the odometry steps and their durations
        between them; ``first``: the drive's index of the first record) from the coarse prior
        ``start`` of the first: every fix the online pass weighed, gated ones too (the batch
        judges them afresh: robust kernels, two starts, the referee, the fallback; the online
        gate's choices do not bind it), and the anchors. ``map_bias`` False: without the map
        offsets even when ``fusion.map_bias.enabled`` (the causal batch that may restart the
        online pass: the online estimate is in the map's frame, as its fixes)."""
        d = np.stack([np.full(3, np.nan) if x is None else x for x in deltas]).reshape(-1, 3)
        use = np.array([r.status in WEIGHED_STATUSES for r in records])
        fix, fix_cov, alternatives = candidates(records)
        anchor = stack(records, "anchor")
        anchors = (anchor, stack(records, "anchor_cov")) if np.isfinite(anchor).any() else None
        fusion = self.run_cfg.fusion
        if not map_bias and fusion.map_bias.enabled:
            fusion = dataclasses.replace(
                fusion, map_bias=dataclasses.replace(fusion.map_bias, enabled=False)
            )
        return solve_batch(fusion, start, self.prior_cov0, d, np.asarray(dts),
                           fix, fix_cov, use, initial=stack(records, "est"),
                           compute_covariance=compute_covariance,
                           alternatives=alternatives, anchors=anchors,
                           first_step=first)  # fmt: skip

    def _box_prior(self, rec: FrameRecord) -> np.ndarray:
        """The frame's coarse prior: the truth moved by the paper's sampled offset (seeded
        by the frame's key), as a GPS would give it."""
        off = sample_init_offset(self._key(rec), self.cfg.sample.init)
        return apply_offset(MapPose(torch.tensor(rec.gt)), *off).numpy().astype(np.float64)

    def _fix(self, fr: SequenceFrame, rec: FrameRecord) -> None:
        """The SIBCL fix from the prior (none inside a simulated outage)."""
        if self.m.fixer is None:
            return
        assert self.state.t_first is not None
        t_rel = rec.timestamp - self.state.t_first
        if any(len(w) == 2 and w[0] <= t_rel < w[1] for w in self.cfg.outages_s):
            rec.status = "outage"
            return
        key = self._key(rec)
        step = self.state.deltas[-1] if self.state.records else None
        self.m.fixer.refine(fr, rec, key, step)
        if self.cfg.fix_outlier_fraction > 0 and rec.status == "fix":
            self.m.fixer.inject_outlier(rec, key)
        self._anchor(fr, rec, key)
        self._probe_fix(fr, rec, key)

    def _anchor(self, fr: SequenceFrame, rec: FrameRecord, key: str) -> None:
        """Every ``anchor_every_frames`` frames of a fused mode, a second fix of the frame
        from its own coarse prior (:meth:`_box_prior`), blind to the loop: the batch's
        referee of the loop's fixes, which all follow the fused prior and so may agree on a
        wrong drive. Frame 0's own fix already starts from that prior. Every frame of the first
        ``anchor_warmup_frames`` gets one, so a wrong first fix is refuted within a few frames."""
        every, k = self.cfg.anchor_every_frames, len(self.state.records)
        if not every or not self.mode.fuse or (k % every and k >= self.cfg.anchor_warmup_frames):
            return
        second = self._anchor_fix(fr, rec, key, self._box_prior(rec)) if k > 0 else rec
        if second.status == "fix" and second.has_fix:
            rec.anchor, rec.anchor_cov = second.fix.copy(), second.fix_cov.copy()
        volume = self.m.fixer.last_volume  # the anchor search's (frame 0: the frame's own)
        if volume is not None:  # kept with anchor_accumulate_frames only
            rec.anchor_volume, rec.anchor_lattice = volume.log_prob, volume.lattice
            self._accumulated_anchor(fr, rec, key, volume)

    def _older_volumes(self, n: int) -> tuple[list[SearchVolume], np.ndarray]:
        """The anchor volumes kept by the latest ``n - 1`` records (the odometry unbroken
        from each to the frame being done) and their poses (M, 3) in that frame."""
        records, deltas = self.state.records, self.state.deltas
        k = len(records)  # the frame being done is record k; deltas[m]: step m -> m + 1
        older, poses = [], []
        T = np.zeros(3)
        for m in range(k - 1, max(k - n, -1), -1):
            d = deltas[m] if m < len(deltas) else None
            if d is None or not np.all(np.isfinite(d)):
                break
            T = compose(T, inverse(np.asarray(d, np.float64)))  # X_m = X_m+1 * d_m^-1
            r = records[m]
            if r.anchor_volume.size and np.all(np.isfinite(r.anchor_lattice)):
                older.append(SearchVolume.from_stored(r.anchor_volume, r.anchor_lattice))
                poses.append(T.copy())
        return older, np.array(poses).reshape(-1, 3)

    def _accumulated_anchor(self, fr: SequenceFrame, rec: FrameRecord, key: str,
                            volume: SearchVolume) -> None:  # fmt: skip
        """The anchor from the volumes of the latest ``anchor_accumulate_frames`` frames
        (:func:`accumulate`): its best node refined by a search of ``fix_search_min_m``
        around it, unless the frame's own anchor already lies there (one lattice step and
        one yaw bin)."""
        older, poses = self._older_volumes(self.cfg.anchor_accumulate_frames)
        if not older:
            return
        _, best = accumulate(volume, older, poses)
        rec.anchor_accumulated = len(older) + 1
        if np.all(np.isfinite(rec.anchor)):
            off = best - rec.anchor
            if (np.hypot(*off[:2]) <= volume.step_m
                    and abs(float(wrap_rad(np.array(off[2])))) <= volume.yaw_step_rad):  # fmt: skip
                return
        sigma_m = self.cfg.fix_search_min_m / 3.0
        cov = np.diag([sigma_m**2, sigma_m**2, max(volume.yaw_step_rad, 1e-3) ** 2])
        acc = self._anchor_fix(fr, rec, key, best, cov)
        if acc.status == "fix" and acc.has_fix and not acc.fix_failed:
            rec.anchor, rec.anchor_cov = acc.fix.copy(), acc.fix_cov.copy()

    def _anchor_fix(self, fr: SequenceFrame, rec: FrameRecord, key: str, prior: np.ndarray,
                    prior_cov: np.ndarray | None = None) -> FrameRecord:  # fmt: skip
        """An anchor's second fix (:meth:`_second_fix`), replaced by the frame's simulated
        anchor outlier where ``fix_outlier_fraction`` draws one (the same draw for the frame's
        own anchor and its accumulated one)."""
        second = self._second_fix(fr, rec, key, prior, prior_cov)
        if self.cfg.fix_outlier_fraction > 0 and second.status == "fix":
            self.m.fixer.inject_outlier(second, key + "#anchor")
        return second

    def _second_fix(self, fr: SequenceFrame, rec: FrameRecord, key: str, prior: np.ndarray,
                    prior_cov: np.ndarray | None = None) -> FrameRecord:  # fmt: skip
        """A second fix of frame ``fr`` (an anchor's or a probe's) from ``prior`` (with
        ``prior_cov``: the search window it spans), from the frame's own points only: a record
        of its own, ``rec`` and the multi-frame history untouched."""
        assert self.m.fixer is not None
        second = FrameRecord(rec.index, rec.name, rec.timestamp, rec.gt, rec.roll_pitch,
                             rec.height_m, prior=prior, prior_cov=prior_cov)  # fmt: skip
        self.m.fixer.refine(fr, second, key, history=False)
        return second

    def _probe_fix(self, fr: SequenceFrame, rec: FrameRecord, key: str) -> None:
        """While a probe is under way: its pose moved to this frame by the odometry step and a
        fix searched around it in the window of the loop's own (``rec.prior_cov``); a frame
        without a step ends the probe (its pose is lost)."""
        probe, s = self._probe, self.state
        if probe is None:
            return
        if rec.rebatched:  # the loop it was to be compared with is gone
            self._probe = None
            return
        delta = s.deltas[-1] if s.deltas else None
        if delta is None or not np.all(np.isfinite(delta)) or rec.prior_cov is None:
            log.info("frame %s: the probe of refuting anchors ends (no odometry step)", rec.name)
            self._probe = None
            return
        probe.pose = compose(probe.pose, np.asarray(delta, np.float64))
        rec.probe_step, rec.probe, rec.probe_cov = len(probe.diffs) + 1, probe.pose.copy(), \
            probe.cov.copy()  # fmt: skip
        if rec.status != "outage" and self.m.fixer is not None:
            p = self._second_fix(fr, rec, key, probe.pose.copy(), np.array(rec.prior_cov))
            if p.status == "fix" and p.has_fix and not p.fix_failed:
                rec.probe_fix, rec.probe_peak_logit = p.fix.copy(), p.fix_peak_logit
        probe.diffs.append(probe_difference(rec))

    def _judge_probe(self, rec: FrameRecord) -> None:
        """After ``anchor_probe_frames`` probe frames: restart the online smoother at the
        probe (its newest fix, else its pose; the covariance of the anchors' restart) when
        its searches outscored the loop's by ``anchor_probe_margin`` on average and on more
        than half of the frames scored, else refuse the anchors (``"probe"``)."""
        probe, cfg = self._probe, self.cfg
        if probe is None or len(probe.diffs) < cfg.anchor_probe_frames:
            return
        self._probe = None
        d = np.array(probe.diffs, np.float64)
        d = d[np.isfinite(d)]
        mean = float(d.mean()) if len(d) else math.nan
        wins = int((d > 0).sum())
        if not (len(d) and mean >= cfg.anchor_probe_margin and 2 * wins > len(d)):
            log.info("frame %s: the probe of refuting anchors scored no better than the loop "
                     "(mean logit difference %.2f, %d of %d frames): no restart", rec.name,
                     mean, wins, len(d))  # fmt: skip
            rec.restart_refused = "probe"
            return
        pose = rec.probe_fix if np.all(np.isfinite(rec.probe_fix)) else probe.pose
        log.warning("frame %s: the probe of refuting anchors outscored the loop (mean logit "
                    "difference %.2f, %d of %d frames; %.1f m off): restarting it there",
                    rec.name, mean, wins, len(d),
                    float(np.hypot(*(pose - rec.prior)[:2])))  # fmt: skip
        rec.prior, rec.prior_cov, rec.restarted_by = pose.copy(), probe.cov.copy(), "anchors"
        self.smoother = None

    def _fuse(self, rec: FrameRecord) -> None:
        """The estimate: the iSAM2 update with the fix, or (no fusion) the fix itself, the
        prior where it failed."""
        if not self.mode.fuse:
            ok = not rec.fix_failed and rec.has_fix
            rec.est = rec.fix.copy() if ok else rec.prior.copy()
            rec.est_cov = fix_covariance(rec.fix_cov, self.run_cfg.fusion.fix) if ok else \
                self.prior_cov0  # fmt: skip
            rec.status = "used" if ok else rec.status
            return
        t0 = time.perf_counter()
        self._judge_probe(rec)
        if not rec.relocalized:
            self._judge_anchor(rec)
        if not rec.relocalized:
            self._judge_dissent(rec)
        if rec.restarted_by == "fixes":  # the loop a probe was to be compared with is gone
            self._probe = None
        decision = self._correct(rec, len(self.state.records))
        if rec.status not in NO_FIX_STATUSES or decision.used:
            rec.status = decision.reason
        if rec.relocalized and rec.has_fix and rec.status not in NO_FIX_STATUSES:
            rec.status = "refuted"
        rec.mahalanobis2 = decision.mahalanobis2
        rec.est, rec.est_cov = self.smoother.estimate()
        self.state.timing["fusion_s"] += time.perf_counter() - t0

    def _judge_anchor(self, rec: FrameRecord) -> None:
        """Score the frame's anchor against the online prediction; when the latest
        2 ``anchor_relocalize_after`` anchors judged since the last restart refute the loop
        (:func:`refuting_anchors`), restart the online smoother at the refuting anchors pooled
        (:func:`restart_pose`; ``rec.relocalized``; the next :meth:`_correct` starts it)."""
        if not np.all(np.isfinite(rec.anchor)) or rec.prior_cov is None:
            return
        cfg = self.cfg
        C_anchor = fix_covariance(rec.anchor_cov, self.run_cfg.fusion.fix)
        rec.anchor_m2 = mahalanobis2(rec.anchor, rec.prior, rec.prior_cov + C_anchor)
        n = cfg.anchor_relocalize_after
        if not n or self._probe is not None or rec.restart_refused:
            return
        # the window: the latest 2n anchors judged since the last restart or probe refusal
        recent = [rec]
        for r in reversed(self.state.records):
            if len(recent) == 2 * n or r.relocalized or r.restart_refused == "probe":
                break
            if np.isfinite(r.anchor_m2):
                recent.append(r)
        if len(recent) < n:
            return
        recent.reverse()
        gate = self.run_cfg.fusion.fix.gate_chi2
        ests, anchors = stack(recent, "prior"), stack(recent, "anchor")
        support = refuting_anchors(ests, anchors, np.array([r.anchor_m2 > gate for r in recent]),
                                   cfg.anchor_agree_m, cfg.anchor_agree_deg, n)  # fmt: skip
        if support is not None:
            pose, cov = restart_pose(ests, anchors, support, C_anchor, cfg.anchor_restart_sigma_m)
            if cfg.anchor_probe_frames and self._probe_fair(pose, rec):
                log.info("frame %s: %d anchors refute the online estimate (%.1f m off): "
                         "probing their place for %d frames", rec.name, int(support.sum()),
                         float(np.hypot(*(pose - rec.prior)[:2])),
                         cfg.anchor_probe_frames)  # fmt: skip
                self._probe = _Probe(pose.copy(), cov.copy())
                rec.probe_step, rec.probe, rec.probe_cov = 0, pose.copy(), cov.copy()
                return
            if cfg.anchor_dissent_check and self._dissent_contradicts(pose, rec):
                rec.restart_refused = "dissent"
                return
            if self._loop_consensus(rec):
                rec.restart_refused = "consensus"
                return
            log.warning("frame %s: %d anchors refute the online estimate (%.1f m off): "
                        "restarting it at them", rec.name, int(support.sum()),
                        float(np.hypot(*(pose - rec.prior)[:2])))  # fmt: skip
            rec.prior, rec.prior_cov, rec.restarted_by = pose, cov, "anchors"
            self.smoother = None

    def _probe_fair(self, pose: np.ndarray, rec: FrameRecord) -> bool:
        """True when a probe can compare the anchors' place with the loop: after the warm-up
        (a young loop stands on one frame's fix, which the warm-up anchors outvote) and with
        that place outside the loop's own search window (3 sigma of the prediction, at least
        ``fix_search_min_m``: a window holding both places already chose between them, and a
        wider window's best mode would outscore any probe). Not with multi-frame fixes: the
        loop's searches score more points than a probe's single frame."""
        if len(self.state.records) < self.cfg.anchor_warmup_frames or rec.prior_cov is None:
            return False
        if self.cfg.fix_frames > 1:
            return False
        window_m = prior_window_m(rec.prior_cov, self.cfg.fix_search_min_m)
        return window_m is not None and bool(np.hypot(*(pose - rec.prior)[:2]) > window_m)

    def _first_fix_m2(self, rec: FrameRecord) -> float:
        """Mahalanobis^2 of the frame's first fix (the search's strongest mode) to its
        prediction (NaN without a fix or a prediction covariance)."""
        if not rec.has_fix or rec.fix_failed or rec.prior_cov is None:
            return math.nan
        C_fix = fix_covariance(rec.fix_cov, self.run_cfg.fusion.fix)
        return mahalanobis2(rec.fix, rec.prior, rec.prior_cov + C_fix)

    def _judge_dissent(self, rec: FrameRecord) -> None:
        """When the first fixes of the latest 2 ``dissent_relocalize_after`` frames since the
        last restart (``rec`` the newest) refute the loop as anchors would
        (:func:`refuting_anchors` on the first fixes against their predictions), restart the
        online smoother at them pooled (``rec.relocalized``; the next :meth:`_correct` starts
        it). A loop that follows alternatives near a wrong estimate is gated by none of them."""
        n, cfg = self.cfg.dissent_relocalize_after, self.cfg
        if not n or not rec.has_fix or rec.prior_cov is None:
            return
        recent = [rec]
        for r in reversed(self.state.records):
            if len(recent) == 2 * n or r.relocalized or r.rebatched:
                break
            if r.has_fix and not r.fix_failed and r.prior_cov is not None:
                recent.append(r)
        if len(recent) < n:
            return
        recent.reverse()
        gate = self.run_cfg.fusion.fix.gate_chi2
        m2 = np.array([self._first_fix_m2(r) for r in recent])
        if not m2[-1] > gate:
            return
        ests, fixes = stack(recent, "prior"), stack(recent, "fix")
        support = refuting_anchors(ests, fixes, m2 > gate, cfg.anchor_agree_m,
                                   cfg.anchor_agree_deg, n)  # fmt: skip
        if support is None:
            return
        # no sigma floor (anchors get anchor_restart_sigma_m): these fixes come from many frames
        # along the road, and a restart as vague as 3 m would widen the next search onto the
        # repeated modes of a periodic road (~10 m apart)
        C_fix = fix_covariance(rec.fix_cov, self.run_cfg.fusion.fix)
        pose, cov = restart_pose(ests, fixes, support, C_fix)
        off_m = float(np.hypot(*(pose - rec.prior)[:2]))
        if off_m < cfg.anchor_agree_m:
            return  # metre-level disagreement is the robust kernels' (a restart drops history)
        log.warning("frame %s: the first fixes of %d of the latest %d frames refute the online "
                    "estimate (%.1f m off): restarting it at them", rec.name,
                    int(support.sum()), len(recent), off_m)  # fmt: skip
        rec.prior, rec.prior_cov, rec.restarted_by = pose, cov, "fixes"
        self.smoother = None

    def _loop_consensus(self, rec: FrameRecord) -> bool:
        """True when at least ``anchor_consensus_veto`` of the first fixes of the latest 2
        ``anchor_every_frames`` frames (at least ``anchor_every_frames`` of them, ``rec`` the
        newest) agree with their predictions (within the gate): then the loop, not the
        anchors that refute it, is believed (0: never)."""
        cfg = self.cfg
        share, every = cfg.anchor_consensus_veto, max(cfg.anchor_every_frames, 1)
        if share <= 0:
            return False
        window = [*self.state.records[-(2 * every - 1) :], rec]
        m2 = np.array([self._first_fix_m2(r) for r in window])
        m2 = m2[np.isfinite(m2)]
        if len(m2) < every:
            return False
        agree = float(np.mean(m2 <= self.run_cfg.fusion.fix.gate_chi2))
        if agree < share:
            return False
        log.info("frame %s: anchors refute the online estimate, but %.0f %% of the loop's "
                 "latest %d first fixes agree with it: no restart", rec.name, 100 * agree,
                 len(m2))  # fmt: skip
        return True

    def _dissent_contradicts(self, pose: np.ndarray, rec: FrameRecord) -> bool:
        """True when the loop's recent dissent speaks against restarting at ``pose`` (the
        newest frame ``rec``): the first fixes of the latest 2 ``anchor_every_frames`` frames
        outside the gate of their predictions, gated or passed over for an alternative (at least
        ``anchor_relocalize_after`` of them) are explained no better by ``pose``, carried to
        their frames by the loop's motion, than by the online estimates. Without such dissent
        (a loop whose fixes all agree with it) the anchors decide alone."""
        cfg, fcfg = self.cfg, self.run_cfg.fusion.fix
        window = self.state.records[-2 * max(cfg.anchor_every_frames, 1) :]
        dissent = [r for r in window if self._first_fix_m2(r) > fcfg.gate_chi2]
        if len(dissent) < max(cfg.anchor_relocalize_after, 1):
            return False
        fixes, est = stack(dissent, "fix"), stack(dissent, "est")
        covs = fix_covariance(stack(dissent, "fix_cov"), fcfg)
        moved = compose(np.broadcast_to(pose, est.shape),
                        between(np.broadcast_to(rec.prior, est.shape), est))  # fmt: skip
        cost_restart = fix_cost(moved, fixes, covs, fcfg.robust_k)
        cost_online = fix_cost(est, fixes, covs, fcfg.robust_k)
        if cost_restart < cost_online:
            return False
        log.info("frame %s: anchors refute the online estimate, but the loop's %d dissenting "
                 "fixes contradict them (cost %.1f at the anchors, %.1f online): no restart",
                 rec.name, len(dissent), cost_restart, cost_online)  # fmt: skip
        return True

    def _correct(self, rec: FrameRecord, k: int) -> FixDecision:
        """The online smoother's update of ``rec``'s node (record ``k``) with its fix
        (started at frame 0, restarted at a frame whose anchors refuted it)."""
        if self.smoother is None:
            cov0 = rec.prior_cov if rec.relocalized else self.prior_cov0
            self.smoother = OnlineSmoother(self.run_cfg.fusion, rec.prior, cov0, first_frame=k)
        # at a restart the frame's fix was searched around the estimate its anchors refuted:
        # the restarted pass starts from the anchors alone (the next fix searches around them)
        own = not rec.relocalized
        fix = rec.fix if rec.has_fix and own else None
        alternatives = (rec.alternatives, rec.alternatives_cov) \
            if len(rec.alternatives) and own else None  # fmt: skip
        logits = None
        if alternatives is not None and len(rec.alternatives_logit) == len(rec.alternatives):
            logits = np.concatenate([[rec.fix_peak_logit], rec.alternatives_logit])
        decision = self.smoother.correct(fix, rec.fix_cov if fix is not None else None,
                                         failed=rec.fix_failed, quality=rec.fix_quality,
                                         alternatives=alternatives, logits=logits)  # fmt: skip
        rec.hypothesis = decision.hypothesis if decision.used else 0
        return decision

    def _advance(self) -> None:
        """Count the frame done; save the progress every ``checkpoint_every_frames``."""
        s, every = self.state, self.cfg.checkpoint_every_frames
        s.done += 1
        if every and s.done % every == 0 and s.done < len(self.drive.seq.indices):
            self._save_progress()

    # ------------------------------------------------------------------ after the last frame
    def _batch_smooth(self) -> None:
        """Batch smoothing of the whole graph (modes with ``batch``); the online estimates are
        kept in ``self.online``."""
        records, seq = self.state.records, self.drive.seq
        if len(records) < 2:
            raise DataError(
                f"{seq.drive.path}: only {len(records)} readable frame(s) (skipped: "
                f"{self.state.skipped}); the sequential localizer needs >= 2"
            )
        self.online = stack(records, "est") if self.mode.batch else None
        self.batch: dict[str, Any] | None = None
        if not self.mode.batch:
            return
        t0 = time.perf_counter()
        res = self._solve(records, self.state.deltas, self.state.dts, records[0].prior)
        for r, e, c in zip(records, res.poses, res.covs, strict=True):
            r.est, r.est_cov = e, c
        self.batch = batch_report(res, [r.index for r in records])
        if res.fallback:
            log.warning("too few fixes agree with the smoothed drive: it is the odometry alone")
        elif res.referee == "anchors":
            log.warning("the anchor fixes refute the loop's fixes: the drive follows the anchors "
                        "and the %d loop fixes that agree with them", res.n_fixes)  # fmt: skip
        self.state.timing["batch_s"] += time.perf_counter() - t0

    def _evaluate(self) -> SmoothResult:
        """The run's result with its summary (errors against the truth, counts, timing)."""
        cache = self.m.cache
        result = SmoothResult(
            cfg=self.run_cfg, out_dir=self.out, records=self.state.records, online=self.online,
            frame=self.drive.frame, T_cam2imu=self.drive.calib.T_cam2imu,
            skipped=self.state.skipped, n_bridged=self.state.n_bridged,
            timing=self.state.timing, total_s=time.perf_counter() - self.t_all,
            checkpoint=self.checkpoint, sat_cache=self._cache_stats() if cache else None,
            calibration=self.m.calibration, batch=self.batch,
        )  # fmt: skip
        result.summary = build_summary(result)
        return result

    def _write(self, result: SmoothResult) -> None:
        """Write the outputs; the folder is marked complete (and the progress removed) last."""
        mark_incomplete(self.out, "sibcl-fg smooth")
        write_outputs(result)
        self.progress_path.unlink(missing_ok=True)
        mark_complete(self.out)

    # ------------------------------------------------------------------ progress
    def _cache_stats(self) -> dict[str, int]:
        """Satellite window statistics, those of the interrupted part of a resumed run added."""
        assert self.m.cache is not None
        now, before = self.m.cache.stats(), self._cache_before
        return {k: v + int(before.get(k, 0)) for k, v in now.items()}

    def _save_progress(self) -> None:
        t0 = time.perf_counter()
        if self.m.cache is not None:
            self.state.sat_cache = self._cache_stats()
        mark_incomplete(self.out, "sibcl-fg smooth")
        P.save_progress(self.progress_path, self.state)
        log.debug("saved the progress (%d frames) in %.2f s", self.state.done,
                  time.perf_counter() - t0)  # fmt: skip

    def _resume(self) -> None:
        """Go on from the saved progress: its records, then the odometry and the online
        smoother replayed over them (KISS-ICP re-registers their scans, iSAM2 gets their
        steps and fixes again), so that the next frame continues as if never interrupted."""
        saved = P.load_progress(self.progress_path)
        P.check_same_config(self.progress_path, saved.config, self.state.config)
        # the fixer adds to this timing dict: keep it, with the saved seconds added
        saved.config, timing = self.state.config, self.state.timing
        for k, v in saved.timing.items():
            timing[k] = timing.get(k, 0.0) + v
        saved.timing = timing
        self.state, self._cache_before = saved, dict(saved.sat_cache)
        log.info("%s: resuming after %d of %d frames (%d records)", self.out, saved.done,
                 len(self.drive.seq.indices), len(saved.records))  # fmt: skip
        from tqdm import tqdm

        for k, rec in enumerate(tqdm(saved.records, desc="replay", unit="frame",
                                     disable=not self.cfg.progress)):  # fmt: skip
            self._replay(k, rec)
        self._probe = probe_of(saved.records)

    def _replay(self, k: int, rec: FrameRecord) -> None:
        """Rebuild the odometry and the online smoother's state of record ``k``."""
        s = self.state
        if self.ahead is not None:
            t0 = time.perf_counter()
            self.odo = _Odometry(self.ahead.pose(rec.index), rec.roll_pitch)
            s.timing["odometry_s"] += time.perf_counter() - t0
        elif self.kiss is not None:
            t0 = time.perf_counter()
            fr = self.drive.seq.load(rec.index)
            self.odo = _Odometry(self._register(fr), rec.roll_pitch)
            s.timing["odometry_s"] += time.perf_counter() - t0
        if not self.mode.fuse:
            return
        if rec.rebatched:
            self.smoother = self._restarted(rec.restart_pose, rec.restart_cov, k - 1)
        if rec.relocalized:
            self.smoother = None
        if self.smoother is not None:
            self.smoother.predict(s.deltas[k - 1], s.dts[k - 1])
        self._correct(rec, k)
        assert self.smoother is not None
        est, _ = self.smoother.estimate()
        if not np.allclose(est, rec.est, rtol=0.0, atol=1e-9, equal_nan=True):
            log.warning("frame %s: the replayed online estimate differs from the saved one "
                        "by %.3g m", rec.name, float(np.abs(est - rec.est)[:2].max()))  # fmt: skip


def smooth(
    cfg: SmoothConfig,
    out_dir: str | Path,
    model: Any = None,
    checkpoint_path: str | Path | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run the sequential localizer on ``cfg.drive`` (:class:`SequentialLocalizer`); returns
    the summary dict (also in ``out_dir/summary.json``)."""
    return SequentialLocalizer(cfg, model, checkpoint_path).run(out_dir, resume=resume)


__all__ = ["STAGES", "SequentialLocalizer", "planar_truth", "prior_box_covariance", "smooth"]
