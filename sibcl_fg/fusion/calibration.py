"""Calibration of the SIBCL fixes' covariance: fitting it on runs and applying it to a config.

A model's calibration is a JSON file ``{"cov_scale": s, ...}`` next to its checkpoint
(:func:`calibration_path`), written by ``sibcl-fg calibrate`` from :func:`fit_fix_calibration`,
optionally with ``"factor_inflation": f`` (chosen on validation drives: how much the fixes'
errors are shared by neighbouring frames). :func:`apply_calibration` returns a new
:class:`~sibcl_fg.fusion.config.FusionConfig` whose ``fix.cov_scale`` is multiplied by ``s``
and whose ``fix.factor_inflation``, unless the config sets it, is ``f``; the config it is given
stays as it is.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import ConfigError

from .config import FusionConfig
from .noise import chi2_3_ppf, fit_cov_scale, nees

log = logging.getLogger(__name__)

CALIBRATION_AUTO = "auto"
"""``calibration`` value that looks for :func:`calibration_path` of the checkpoint."""


def calibration_path(checkpoint: str | Path) -> Path:
    """``<checkpoint without suffix>_calib.json``: where a model's fix calibration lives."""
    p = Path(checkpoint)
    return p.with_name(p.stem + "_calib.json")


def _calibration_file(
    fusion: FusionConfig, calibration: str, checkpoint: str | Path | None
) -> Path | None:
    """The file ``calibration`` names ("": none; "auto": the checkpoint's, when it exists)."""
    if calibration == "":
        return None
    if calibration != CALIBRATION_AUTO:
        return Path(calibration)
    if checkpoint is None:
        return None
    path = calibration_path(checkpoint)
    if not path.is_file():
        log.warning("no fix calibration %s: fixes keep the solver covariance x %g",
                    path, fusion.fix.cov_scale)  # fmt: skip
        return None
    return path


def read_calibration(path: str | Path) -> tuple[float, float | None]:
    """The ``cov_scale`` (finite, > 0) and ``factor_inflation`` (1-1000, None when absent) of
    a calibration JSON; ``ConfigError`` naming the file and the field."""
    try:
        data = json.loads(Path(path).read_text())
        scale = float(data["cov_scale"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(
            f"calibration {path}: expected JSON with a number 'cov_scale' ({err})"
        ) from err
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"calibration {path}: cov_scale must be > 0, got {scale}")
    raw = data.get("factor_inflation")
    if raw is None:
        return scale, None
    try:
        inflation = float(raw)
    except (ValueError, TypeError):
        inflation = math.nan
    if not (math.isfinite(inflation) and 1.0 <= inflation <= 1000.0):
        raise ConfigError(
            f"calibration {path}: factor_inflation must be a number in [1, 1000], got {raw!r}"
        )
    return scale, inflation


def apply_calibration(
    fusion: FusionConfig, calibration: str, checkpoint: str | Path | None
) -> tuple[FusionConfig, dict[str, Any] | None]:
    """``(config, info)``: a copy of ``fusion`` with ``fix.cov_scale`` multiplied by the
    ``cov_scale`` of the calibration file and ``fix.factor_inflation`` the file's when the
    config leaves it unset, and ``{"file", "cov_scale", "effective_cov_scale",
    "factor_inflation", "online_factor_inflation"}`` (the ones in effect); ``(fusion, None)``
    without a file.
    ``calibration``: a JSON path, ``"auto"`` (:func:`calibration_path` of ``checkpoint`` when
    it exists) or ``""`` (none).
    ``fusion`` itself is never changed."""
    path = _calibration_file(fusion, calibration, checkpoint)
    if path is None:
        return fusion, None
    scale, inflation = read_calibration(path)
    own = fusion.fix.factor_inflation
    fix = dataclasses.replace(fusion.fix, cov_scale=fusion.fix.cov_scale * scale,
                              factor_inflation=own if own is not None else inflation)  # fmt: skip
    info = {"file": str(path), "cov_scale": scale, "effective_cov_scale": fix.cov_scale,
            "factor_inflation": fix.inflation,
            "online_factor_inflation": fix.online_inflation}  # fmt: skip
    return dataclasses.replace(fusion, fix=fix), info


def fit_fix_calibration(err: np.ndarray, cov: np.ndarray) -> dict[str, Any]:
    """The covariance scale that makes fixes with world errors ``err`` (N, 3) and solver
    covariances ``cov`` (N, 3, 3) statistically consistent: ``{"cov_scale", "n_fixes",
    "nees_median_raw", "nees_median_scaled", "nees_mean_inliers", "inlier_fraction"}`` (NEES
    of 3-DoF: median 2.37, mean 3 when consistent; inliers: within the 99.9 % gate)."""
    scale = float(fit_cov_scale(err, cov))
    d2 = nees(err, cov)
    d2s = d2 / scale
    inl = d2s <= chi2_3_ppf(0.999)
    return {
        "cov_scale": scale,
        "n_fixes": int(len(err)),
        "nees_median_raw": float(np.nanmedian(d2)),
        "nees_median_scaled": float(np.nanmedian(d2s)),
        "nees_mean_inliers": float(np.mean(d2s[inl])) if inl.any() else None,
        "inlier_fraction": float(np.mean(inl)),
    }


__all__ = [
    "CALIBRATION_AUTO",
    "apply_calibration",
    "calibration_path",
    "fit_fix_calibration",
    "read_calibration",
]
