"""Whether a fix's confidence means something: ranking (AUC), consistency (NEES), reliability.

* :func:`auc`: the area under the ROC curve of a score for a binary outcome (Mann-Whitney U
  with ties counted half), e.g. quality against "position error < 1 m". 0.5 = no information.
* :func:`nees`: normalised estimation error squared ``e^T P^-1 e`` of 3-DoF errors
  ``(east m, north m, yaw rad)`` under covariances ``P``; for a consistent estimator it follows
  a chi-square law with 3 degrees of freedom (median 2.37, mean 3).
* :func:`fit_cov_scale`: the factor ``s`` on ``P`` that brings the median NEES of the kept
  fixes to the chi-square median (a robust calibration; the mean is ruled by the lost fixes).
* :func:`fit_cov_coef`: the heteroscedastic factor ``exp(c0 + c1 logit(peak mass) + c2 cost)``
  on ``P`` by a Student-t likelihood of the errors (robust to lost fixes), its median NEES then
  brought to the chi-square median (``ModelConfig.cov_coef``).
* :func:`correlation_frames`: the integrated autocorrelation time of a series of fix errors
  (frames): how many consecutive fixes share one error, so how much fewer independent fixes a
  drive holds than frames (``FixConfig.factor_inflation``).
* :func:`reliability_table`: fixes binned by predicted position sigma, with the measured RMS
  and median position error per bin (a calibrated sigma lies on the diagonal).
* :func:`confidence_report`: all of it for per-frame records of ``sibcl-fg evaluate``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

CHI2_3_MEDIAN = 2.365973884375338
"""Median of the chi-square distribution with 3 degrees of freedom."""
GOOD_FIX_M = 1.0
"""m: a fix is good when its position error is below this (the AUC's positive class)."""


def auc(score: Any, positive: Any) -> float | None:
    """ROC AUC of ``score`` (higher = more confident) for ``positive`` (bool); None when a class
    is empty. Non-finite scores rank lowest."""
    s = np.asarray(score, dtype=np.float64).reshape(-1)
    y = np.asarray(positive, dtype=bool).reshape(-1)
    if s.size != y.size:
        raise ValueError(f"score has {s.size} entries, positive {y.size}")
    s = np.where(np.isfinite(s), s, -np.inf)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(s.size, dtype=np.float64)
    sorted_s = s[order]
    # average ranks over ties
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def correlation_frames(x: Any, max_lag: int = 100, cutoff: float = 0.05) -> float | None:
    """Integrated autocorrelation time ``1 + 2 sum_k rho_k`` (frames) of the series ``x`` (N,)
    (one error component per frame, NaN where there is no fix), the sum taken up to the first
    lag whose autocorrelation ``rho_k`` (over the pairs both finite) falls below ``cutoff``;
    1 for independent errors. None with fewer than 10 finite values or no variance."""
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    ok = np.isfinite(v)
    if ok.sum() < 10:
        return None
    v = np.where(ok, v - v[ok].mean(), 0.0)
    var = float(np.mean(v[ok] ** 2))
    if var <= 0:
        return None
    tau = 1.0
    for lag in range(1, min(max_lag, len(v) - 1) + 1):
        both = ok[:-lag] & ok[lag:]
        if both.sum() < 5:
            break
        rho = float(np.mean((v[:-lag] * v[lag:])[both])) / var
        if rho < cutoff:
            break
        tau += 2.0 * rho
    return tau


def nees(err: Any, cov: Any) -> np.ndarray:
    """(N,) ``e^T P^-1 e`` for errors (N, 3) and covariances (N, 3, 3); NaN where ``P`` is not
    finite and positive definite."""
    e = np.asarray(err, dtype=np.float64).reshape(-1, 3)
    P = np.asarray(cov, dtype=np.float64).reshape(-1, 3, 3)
    out = np.full(len(e), np.nan)
    ok = np.isfinite(P).all(axis=(1, 2)) & np.isfinite(e).all(axis=1)
    if not ok.any():
        return out
    Ps = 0.5 * (P[ok] + np.swapaxes(P[ok], 1, 2))
    w, V = np.linalg.eigh(Ps)
    pd = (w > 0).all(axis=1)
    z = np.einsum("nji,nj->ni", V, e[ok])  # V^T e
    val = np.where(pd, (z**2 / np.where(w > 0, w, 1.0)).sum(axis=1), np.nan)
    out[np.flatnonzero(ok)] = val
    return out


def fit_cov_scale(err: Any, cov: Any, target: float = CHI2_3_MEDIAN) -> float | None:
    """Scale ``s`` with median NEES of ``(err, s * cov)`` equal to ``target`` (None without a
    finite NEES)."""
    v = nees(err, cov)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    med = float(np.median(v))
    return med / target if med > 0 else None


COV_FIT_NU = 3.0
"""Degrees of freedom of the Student-t law :func:`fit_cov_coef` fits (heavy tails: lost fixes
count, but do not rule the fit)."""


def score_features(mass: Any, cost: Any) -> np.ndarray:
    """(N, 3) ``[1, logit(peak mass), cost per point]``: the features of the fix quality
    (``ModelConfig.quality_coef``, ``scripts/fit_quality.py``) and of the covariance factor
    (``cov_coef``); a missing mass counts as logit 0, as the model drops the term without a
    search."""
    p = np.clip(np.asarray(mass, np.float64), 1e-6, 1 - 1e-6)
    lp = np.nan_to_num(np.log(p / (1 - p)), nan=0.0)
    c = np.nan_to_num(np.asarray(cost, np.float64), nan=0.0, posinf=1e3, neginf=0.0)
    return np.stack([np.ones_like(lp), lp, c], 1)


def fit_cov_coef(
    err: Any, cov: Any, features: Any, nu: float = COV_FIT_NU, target: float = CHI2_3_MEDIAN
) -> np.ndarray | None:
    """``(c0, c1, c2)`` with ``P_k exp(features_k . c)`` the covariance of error k: maximises
    the Student-t (``nu`` dof, 3-D) likelihood ``3/2 h + (nu + 3)/2 log(1 + m2 e^-h / nu)``
    over the frames with a finite NEES ``m2`` (``h = features . c``), then shifts ``c0`` so
    that the median NEES is ``target``. None with fewer than 10 such frames."""
    import torch

    m2 = nees(err, cov)
    X = np.asarray(features, np.float64)
    ok = np.isfinite(m2) & np.isfinite(X).all(1)
    if ok.sum() < 10:
        return None
    # cost per point is ~1e-2: scale the columns so that one step size suits all three
    scale = np.maximum(np.abs(X[ok]).max(0), 1e-12)
    m2_t = torch.tensor(np.maximum(m2[ok], 1e-12))
    X_t = torch.tensor(X[ok] / scale)
    b = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([b], max_iter=500, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        h = X_t @ b
        loss = (1.5 * h + 0.5 * (nu + 3) * torch.log1p(m2_t * torch.exp(-h) / nu)).mean()
        loss.backward()
        return loss

    opt.step(closure)
    c = b.detach().numpy() / scale
    c[0] += math.log(float(np.median(m2[ok] * np.exp(-(X[ok] @ c)))) / target)
    return c


def reliability_table(
    sigma_pred_m: Any, pos_err_m: Any, edges_m: Sequence[float] = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0)
) -> list[dict[str, Any]]:
    """Fixes binned by predicted position sigma ``sqrt(P_ee + P_nn)`` (m): per bin the count,
    the mean predicted sigma, the RMS and the median of the measured position error (m). The
    last bin is open (``edges_m[-1]`` .. inf)."""
    sig = np.asarray(sigma_pred_m, dtype=np.float64).reshape(-1)
    err = np.asarray(pos_err_m, dtype=np.float64).reshape(-1)
    edges = [*(float(e) for e in edges_m), math.inf]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (sig >= lo) & (sig < hi) & np.isfinite(err)
        n = int(m.sum())
        rows.append({
            "sigma_from_m": lo,
            "sigma_to_m": hi if math.isfinite(hi) else None,
            "n": n,
            "sigma_mean_m": float(sig[m].mean()) if n else None,
            "error_rms_m": float(np.sqrt((err[m] ** 2).mean())) if n else None,
            "error_median_m": float(np.median(err[m])) if n else None,
        })  # fmt: skip
    return rows


def record_column(records: Sequence[Mapping[str, Any]], name: str) -> np.ndarray:
    """(N,) float64 column of per-frame records (NaN where empty)."""
    return np.array([np.nan if r.get(name) is None else r[name] for r in records], np.float64)


_col = record_column


def kept_fixes(records: Sequence[Mapping[str, Any]], min_quality: float = 0.0) -> np.ndarray:
    """(N,) bool: the fixes a consumer keeps: not failed and quality >= ``min_quality`` (a
    frame without a quality score counts as 1)."""
    quality = record_column(records, "quality")
    failed = record_column(records, "failed") != 0
    return ~failed & (np.nan_to_num(quality, nan=1.0) >= min_quality)


def record_errors(records: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) errors (east m, north m, yaw rad) and (N, 3, 3) covariances of per-frame records
    (``east_m``, ``north_m``, ``yaw_deg``, ``cov_*`` columns)."""
    e = np.stack([_col(records, "east_m"), _col(records, "north_m"),
                  np.radians(_col(records, "yaw_deg"))], axis=1)  # fmt: skip
    c = {k: _col(records, f"cov_{k}") for k in ("ee", "en", "ey", "nn", "ny", "yy")}
    P = np.stack([
        np.stack([c["ee"], c["en"], c["ey"]], -1),
        np.stack([c["en"], c["nn"], c["ny"]], -1),
        np.stack([c["ey"], c["ny"], c["yy"]], -1),
    ], axis=1)  # fmt: skip
    return e, P


def confidence_report(
    records: Sequence[Mapping[str, Any]], cov_scale: float = 1.0, min_quality: float = 0.0
) -> dict[str, Any]:
    """AUCs (quality, -cost, -predicted sigma) for "position error < 1 m", NEES of the kept
    fixes (not failed, quality >= ``min_quality``) under ``cov_scale * P``, and the
    reliability table."""
    e, P = record_errors(records)
    P = P * float(cov_scale)
    pos = np.hypot(e[:, 0], e[:, 1])
    good = pos < GOOD_FIX_M
    quality = _col(records, "quality")
    cost = _col(records, "cost")
    sigma = np.sqrt(P[:, 0, 0] + P[:, 1, 1])
    kept = kept_fixes(records, min_quality)
    v = nees(e[kept], P[kept])
    vf = v[np.isfinite(v)]
    return {
        "n": int(len(records)),
        "n_kept": int(kept.sum()),
        "good_fix_m": GOOD_FIX_M,
        "good_pct": float(100.0 * good.mean()) if len(good) else None,
        "auc": {
            "quality": auc(quality, good),
            "neg_cost": auc(-cost, good),
            "neg_sigma": auc(-sigma, good),
        },
        "kept_good_pct": float(100.0 * good[kept].mean()) if kept.any() else None,
        "nees": {
            "median": float(np.median(vf)) if vf.size else None,
            "mean": float(np.mean(vf)) if vf.size else None,
            "within_chi2_95_pct": float(100.0 * (vf <= 7.8147).mean()) if vf.size else None,
        },
        "cov_scale": float(cov_scale),
        "reliability": reliability_table(sigma[kept], pos[kept]),
    }


__all__ = [
    "CHI2_3_MEDIAN",
    "GOOD_FIX_M",
    "auc",
    "confidence_report",
    "fit_cov_coef",
    "correlation_frames",
    "fit_cov_scale",
    "kept_fixes",
    "score_features",
    "nees",
    "record_column",
    "record_errors",
    "reliability_table",
]
