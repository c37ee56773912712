"""The SIBCL satellite fix of one frame: the model, the crop around the prior, the refinement.

:func:`load_model` builds the model of a smooth config. :class:`SatelliteFixer` turns a frame
and its prior into a fix (pose and the solver's covariance in the drive's local frame) or a
status saying why there is none: the crop comes from the cached satellite windows around the
prior (never the truth); the LiDAR points used are those inside it.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sibcl_fg.data.build import RawFrame, build_sample
from sibcl_fg.data.sample import collate_samples
from sibcl_fg.data.sampling import frame_rng
from sibcl_fg.data.satmap import SatCrop, SatelliteCoverageError
from sibcl_fg.fusion.se2 import compose, inverse, wrap_rad
from sibcl_fg.geometry.geodesy import LocalFrame

from .accumulate import SearchVolume
from .config import SmoothConfig
from .records import FrameRecord
from .satcache import SatFeatureCache

log = logging.getLogger(__name__)

SEARCH_MIN_WINDOW_M = 3.0
"""m: the default smallest half window of the search around a fused prior
(``SmoothConfig.fix_search_min_m``)."""

OUTLIER_STREAM = 7
"""Random stream of :func:`~sibcl_fg.data.sampling.frame_rng` for the simulated outliers."""

ALTERNATIVE_SIGMA_M = 0.5
ALTERNATIVE_SIGMA_YAW_DEG = 1.5
"""Added to the fix's covariance for an alternative: a search lattice node, not refined."""


def load_model(cfg: SmoothConfig) -> tuple[Any, Path, torch.device]:
    """The SIBCL model of ``cfg.checkpoint`` (or the bundled one) with ``cfg.model`` overrides,
    in eval mode on ``cfg.device``: ``(model, checkpoint path, device)``."""
    from sibcl_fg.checkpoint import (
        load_checkpoint,
        load_state_checked,
        model_config_of,
        resolve_checkpoint,
    )
    from sibcl_fg.models import SIBCLModel
    from sibcl_fg.runtime import resolve_device

    path = resolve_checkpoint(cfg.checkpoint or None)
    ckpt = load_checkpoint(path, map_location="cpu")
    model_cfg = model_config_of(ckpt, cfg.model)
    model = SIBCLModel(model_cfg)
    diffs = load_state_checked(model, ckpt, model_cfg, source=path)
    if diffs:
        log.info("model config differs from the checkpoint's: %s", "; ".join(diffs))
    device = resolve_device(cfg.device)
    model.to(device).eval()
    return model, path, device


def check_search_window(model: Any, cfg: SmoothConfig, frame: LocalFrame) -> None:
    """Refuse, before the first frame, a model whose search window (``model.search.window_m``)
    is wider than the ``sample.sat_size_px`` crop at the drive's metres per tile pixel: the
    first fix (the prior box, or every fix of mode single) would search off the crop. The
    scale is known only here, where the model, the sample config and the drive meet."""
    model_cfg = getattr(model, "cfg", None)
    if getattr(model_cfg, "mode", None) != "search":
        return
    from sibcl_fg.solver.search import check_search_fits_crop

    gamma = frame.pixel_gamma(cfg.sat_zoom, cfg.sat_scale)
    check_search_fits_crop(
        model_cfg.search,
        cfg.sample.sat_size_px,
        gamma,
        size_key="sample.sat_size_px",
        window_key="model.search.window_m",
    )


def search_window(
    model: Any, rec: Any, crop: Any, min_window_m: float = SEARCH_MIN_WINDOW_M
) -> torch.Tensor | None:
    """(1,) half window of the search: 3 sigma of the prior's position covariance, at least
    ``min_window_m``, at most the crop's half side less 5 m (None: the model's configured
    window, e.g. the paper's prior box of frame 0 or mode single)."""
    if getattr(model.cfg, "mode", "lm") != "search" or rec.prior_cov is None:
        return None
    w = prior_window_m(rec.prior_cov, min_window_m)
    if w is None:
        return None
    half = crop.gamma * crop.size / 2.0 - 5.0
    return torch.tensor([min(w, half)], dtype=torch.float64)


def prior_window_m(prior_cov: np.ndarray, min_window_m: float) -> float | None:
    """m: 3 sigma of a prior's position covariance (its largest axis), at least
    ``min_window_m`` (None: not finite); the search window before the crop's clamp."""
    C = np.asarray(prior_cov, np.float64)[:2, :2]
    if not np.all(np.isfinite(C)):
        return None
    sigma = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (C + C.T)).max()), 0.0))
    return max(3.0 * sigma, float(min_window_m))


def _to_local(frame: LocalFrame, crop: SatCrop, pose_crop: np.ndarray) -> np.ndarray:
    """A pose (east, north, yaw) in the crop's local frame -> the drive's local frame."""
    lat, lon, _ = crop.local_frame().to_latlon(np.array([pose_crop[0], pose_crop[1]]))
    en = np.asarray(frame.to_local(float(lat), float(lon)), np.float64)
    return np.array([en[0], en[1], float(pose_crop[2])])


class SatelliteFixer:
    """SIBCL fixes of the frames of one drive (``model`` on ``device``, ``calib`` the drive's
    KITTI calibration, ``frame`` its local frame); per-stage seconds add up in ``timing``."""

    def __init__(
        self,
        cfg: SmoothConfig,
        model: Any,
        cache: SatFeatureCache,
        calib: Any,
        frame: LocalFrame,
        device: torch.device,
        timing: dict[str, float],
    ) -> None:
        check_search_window(model, cfg, frame)
        self.cfg, self.model, self.cache = cfg, model, cache
        self.calib, self.frame, self.device, self.timing = calib, frame, device, timing
        # the point sets of the last fix_frames - 1 frames, each with its pose (dx_m, dy_m,
        # dyaw_rad) in the levelled frame of the newest frame: a multi-frame fix joins them
        self._history: deque[tuple[Any, np.ndarray]] = deque()
        # the search volume of the latest refinement (None: no search, it failed, or no
        # anchor_accumulate_frames): the localizer keeps the anchors' (:mod:`.accumulate`)
        self.last_volume: SearchVolume | None = None
        self._keep_volume = cfg.anchor_accumulate_frames > 1

    def refine(
        self,
        fr: Any,
        rec: FrameRecord,
        key: str,
        step: np.ndarray | None = None,
        history: bool = True,
    ) -> None:
        """One SIBCL refinement of frame ``fr`` from ``rec.prior``; fills ``rec.fix``,
        ``fix_cov``, ``fix_failed``, ``fix_quality``, the alternatives and ``status``
        (``fix``, ``failed`` or ``no_coverage``). ``step``: the odometry step from the previous
        frame (None: unknown, the earlier frames' points are dropped). ``history`` False: a
        second fix of the same frame (an anchor) from its own points only, the multi-frame
        history untouched."""
        t0 = time.perf_counter()
        self.last_volume = None
        lat_p, lon_p, _ = self.frame.to_latlon(np.array([rec.prior[0], rec.prior[1]]))
        g0 = self.cache.gafe_ms
        try:
            crop, levels = self.cache.crop(float(lat_p), float(lon_p), self.cfg.sample.sat_size_px)
        except SatelliteCoverageError as err:
            log.warning("frame %s: %s", fr.name, err)
            rec.status = "no_coverage"
            self.timing["sample_s"] += time.perf_counter() - t0
            return
        gafe_window_s = (self.cache.gafe_ms - g0) / 1e3
        self.timing["gafe_s"] += gafe_window_s
        batch = self._sample(fr, crop, key, (float(lat_p), float(lon_p), float(rec.prior[2])))
        self.timing["sample_s"] += time.perf_counter() - t0 - gafe_window_s
        points, joined = self._points(batch, step) if history else (None, 1)
        window = search_window(self.model, rec, crop, self.cfg.fix_search_min_m)
        pred = self.model.predict(batch, levels, window, points)
        self.timing["gafe_s"] += pred["timing"]["gafe_ms"] / 1e3
        self.timing["lm_s"] += pred["timing"]["lm_ms"] / 1e3
        self._read_prediction(pred, crop, rec, joined)

    def _sample(
        self, fr: Any, crop: SatCrop, key: str, prior_latlon_yaw: tuple[float, float, float]
    ) -> Any:
        """The model's batch of one frame: image, LiDAR points inside the crop, the prior."""
        calib = self.calib
        lat, lon, _, roll, pitch, yaw = (float(v) for v in fr.oxts[:6])
        raw = RawFrame(
            image_rgb=fr.image, K=calib.K, points_velo=fr.points, T_velo2cam=calib.T_velo2cam2,
            T_cam2imu=calib.T_cam2imu, lat=lat, lon=lon, roll=roll, pitch=pitch, yaw=yaw,
            sat=crop, timestamp=fr.timestamp, ids={"key": key, "frame": fr.name},
        )  # fmt: skip
        sample = build_sample(raw, self.cfg.sample, init_latlon_yaw=prior_latlon_yaw)
        return collate_samples([sample]).to(self.device)

    def _points(self, batch: Any, step: np.ndarray | None) -> tuple[Any, int]:
        """The multi-frame point set of this frame and the ones before it (None with
        ``fix_frames`` 1: the model uses the frame's own) and the number of frames it joins."""
        k = int(self.cfg.fix_frames)
        if k <= 1:
            return None, 1
        from sibcl_fg.models import PointSet

        t0 = time.perf_counter()
        with torch.no_grad():
            own = self.model.point_set(batch)
        self.timing["gafe_s"] += time.perf_counter() - t0
        if step is None or not np.all(np.isfinite(step)):
            self._history.clear()
        else:  # pose of frame j in this frame = step^-1 * (its pose in the previous frame)
            back = inverse(np.asarray(step, np.float64))
            self._history = deque((ps, compose(back, T)) for ps, T in self._history)
        dtype = own.points_level.dtype
        sets = [own] + [ps.moved(torch.tensor(T[None], dtype=dtype, device=self.device))
                        for ps, T in self._history]  # fmt: skip
        self._history.appendleft((own, np.zeros(3)))
        while len(self._history) > k - 1:
            self._history.pop()
        return PointSet.cat(sets), len(sets)

    def _read_alternatives(self, pred: dict[str, Any], crop: SatCrop, rec: FrameRecord) -> None:
        """The search's other modes in the local frame, with the fix's covariance widened by
        a lattice node's uncertainty."""
        search = pred.get("search")
        if not self.cfg.fix_alternatives or search is None:
            return
        poses = search.poses[0, 1:].detach().cpu().double().numpy()
        logits = search.peak_logits[0, 1:].detach().cpu().double().numpy()
        ok = np.isfinite(logits) & np.all(np.isfinite(poses), -1)
        alts = [_to_local(self.frame, crop, a) for a in poses[ok]]
        if not alts:
            return
        rec.alternatives_logit = logits[ok].copy()
        widen = np.diag([ALTERNATIVE_SIGMA_M**2, ALTERNATIVE_SIGMA_M**2,
                         math.radians(ALTERNATIVE_SIGMA_YAW_DEG) ** 2])  # fmt: skip
        rec.alternatives = np.stack(alts)
        rec.alternatives[:, 2] = wrap_rad(rec.alternatives[:, 2])
        rec.alternatives_cov = np.broadcast_to(rec.fix_cov + widen, (len(alts), 3, 3)).copy()

    def _read_prediction(
        self, pred: dict[str, Any], crop: SatCrop, rec: FrameRecord, joined: int = 1
    ) -> None:
        """The model's output -> the record's fix in the drive's local frame, or ``failed``;
        ``joined``: the frames whose points the fix used."""
        pose_crop = pred["pose"][0].detach().cpu().double().numpy()
        failed = bool(pred["failed"][0])
        cov = pred["covariance"][0].detach().cpu().double().numpy()
        rec.fix_failed = failed
        rec.fix_quality = float(pred["quality"][0]) if pred.get("quality") is not None else 1.0
        search = pred.get("search")
        if search is not None:
            rec.fix_peak_logit = float(search.peak_logits[0, 0])
            if self._keep_volume and not bool(search.failed[0]):
                yaw = search.yaw_offsets
                self.last_volume = SearchVolume(
                    search.log_prob[0].detach().cpu().float().numpy().copy(),
                    np.asarray(rec.prior, np.float64).copy(), float(search.step_m[0]),
                    float(yaw[1] - yaw[0]) if len(yaw) > 1 else 0.0,
                )  # fmt: skip
        if failed or not np.all(np.isfinite(pose_crop)):
            rec.status = "failed"
            return
        fix = _to_local(self.frame, crop, pose_crop)
        fix[2] = math.remainder(fix[2], 2 * math.pi)
        if self.cfg.fix_frames_cov_inflate and joined > 1:
            # each frame's points enter `joined` consecutive fixes: as independent factors they
            # would count each point that many times (K-frame fixes: sigma ~ 1/sqrt(K) of a
            # single frame's, their errors shared by their neighbours); times K keeps the
            # information per frame of the single-frame fixes
            cov = cov * float(joined)
        rec.fix, rec.fix_cov = fix, cov
        rec.status = "fix"
        self._read_alternatives(pred, crop, rec)

    def inject_outlier(self, rec: FrameRecord, key: str) -> None:
        """Replace the fix by a gross outlier with probability ``fix_outlier_fraction`` (the
        covariance is kept: the fusion must notice by itself)."""
        rng = frame_rng(key, self.cfg.sample.init.seed, stream=OUTLIER_STREAM)
        if rng.uniform() >= self.cfg.fix_outlier_fraction:
            return
        lo, hi = (float(v) for v in self.cfg.fix_outlier_range_m)
        r, phi = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi)
        rec.fix = rec.fix + np.array([r * math.cos(phi), r * math.sin(phi), 0.0])
        rec.outlier = True


__all__ = [
    "SEARCH_MIN_WINDOW_M",
    "SatelliteFixer",
    "check_search_window",
    "load_model",
    "prior_window_m",
    "search_window",
]
