"""Confidence of fixes (AUC, NEES, covariance scale, reliability), bootstrap intervals of the
Table I medians and the signed bias, and the per-frame run reader."""

from __future__ import annotations

import numpy as np
import pytest

from sibcl_fg.errors import DataError
from sibcl_fg.eval.confidence import (
    CHI2_3_MEDIAN,
    auc,
    confidence_report,
    correlation_frames,
    fit_cov_coef,
    fit_cov_scale,
    kept_fixes,
    nees,
    reliability_table,
    score_features,
)
from sibcl_fg.eval.metrics import bootstrap_ci, metrics_dict, signed_stats
from sibcl_fg.eval.per_frame import CSV_COLUMNS, per_frame_csv, read_run


def test_auc_ranks_and_ties() -> None:
    y = np.array([True, True, False, False])
    assert auc([4, 3, 2, 1], y) == 1.0
    assert auc([1, 2, 3, 4], y) == 0.0
    assert auc([1, 1, 1, 1], y) == 0.5
    assert auc([3, 1, 2, 0], y) == 0.75  # one of the four pairs ranked wrong
    assert auc([np.nan, 1, 0, 0.5], y) == 0.5  # NaN ranks lowest
    assert auc([1, 2], [True, True]) is None  # one class only


def test_nees_and_the_fitted_scale_of_gaussian_errors() -> None:
    rng = np.random.default_rng(0)
    P = np.diag([0.04, 0.09, 1e-4])
    e = rng.multivariate_normal(np.zeros(3), 4.0 * P, size=4000)  # covariance 4x too small
    v = nees(e, np.broadcast_to(P, (4000, 3, 3)))
    np.testing.assert_allclose(v[:3], np.einsum("ni,ij,nj->n", e[:3], np.linalg.inv(P), e[:3]))
    assert np.median(v) == pytest.approx(4.0 * CHI2_3_MEDIAN, rel=0.1)
    s = fit_cov_scale(e, np.broadcast_to(P, (4000, 3, 3)))
    assert s == pytest.approx(4.0, rel=0.1)
    bad = np.full((2, 3, 3), np.nan)
    assert np.isnan(nees(e[:2], bad)).all() and fit_cov_scale(e[:2], bad) is None


def test_reliability_bins_and_the_report_on_records() -> None:
    rows = reliability_table([0.1, 0.1, 0.7, 9.0], [0.2, 0.0, 1.0, 3.0], edges_m=(0.0, 0.5, 5.0))
    assert [r["n"] for r in rows] == [2, 1, 1] and rows[-1]["sigma_to_m"] is None
    assert rows[0]["error_rms_m"] == pytest.approx(np.sqrt(0.02))
    recs = []
    for err, q, failed in [(0.2, 0.9, 0), (0.4, 0.8, 0), (3.0, 0.1, 0), (2.0, 0.2, 1)]:
        recs.append({"east_m": err, "north_m": 0.0, "yaw_deg": 0.1, "quality": q,
                     "cost": 1.0 - q, "failed": failed, "cov_ee": 0.04, "cov_en": 0.0,
                     "cov_ey": 0.0, "cov_nn": 0.04, "cov_ny": 0.0, "cov_yy": 1e-4})  # fmt: skip
    assert kept_fixes(recs, 0.5).tolist() == [True, True, False, False]
    rep = confidence_report(recs, cov_scale=1.0, min_quality=0.5)
    assert rep["auc"]["quality"] == 1.0 and rep["auc"]["neg_cost"] == 1.0
    assert rep["n_kept"] == 2 and rep["kept_good_pct"] == 100.0


def test_bootstrap_intervals_and_signed_bias() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0.5, 1.0, 400)
    lo, hi = bootstrap_ci(x)
    assert lo < np.median(x) < hi and hi - lo < 0.4
    assert bootstrap_ci(x) == (lo, hi)  # seeded: reproducible
    assert bootstrap_ci([1.0]) == (None, None)
    s = signed_stats(x)
    assert s["ci95_mean"][0] < 0.5 < s["ci95_mean"][1]
    m = metrics_dict(x, -x, 0.1 * x)
    assert m["signed"]["longitudinal"]["median"] == pytest.approx(-np.median(x))
    assert (
        m["ci95_median"]["lateral"][0] <= m["lateral"]["median"] <= m["ci95_median"]["lateral"][1]
    )
    far = metrics_dict([6.0, 0.1], [0.0, 0.1], [0.0, 0.0])
    assert far["lost_pct"] == 50.0


def test_read_run_names_the_missing_file_or_column(tmp_path) -> None:
    with pytest.raises(DataError, match="per_frame.csv: not found"):
        read_run(tmp_path)
    rec = {c: 0.0 for c in CSV_COLUMNS}
    rec.update(index=0, frame_id="a/b/0.png", failed=0, peak_mass=None)
    (tmp_path / "per_frame.csv").write_text(per_frame_csv([rec]))
    assert len(read_run(tmp_path, need=("east_m",))) == 1
    with pytest.raises(DataError, match="no peak_mass column"):
        read_run(tmp_path, need=("peak_mass",))


def test_fit_cov_coef_recovers_a_heteroscedastic_factor() -> None:
    """Errors drawn with covariance P exp(x . c): the fit finds c1, c2 back (c0 then sets the
    median NEES to the chi-square median), and the fitted covariance ranks the fixes, where
    P alone does not; a few gross outliers (lost fixes) do not pull it far."""
    rng = np.random.default_rng(0)
    n = 3000
    mass = rng.uniform(0.02, 0.9, n)
    cost = rng.uniform(0.0, 0.02, n)
    X = score_features(mass, cost)
    c_true = np.array([-1.0, -0.8, 60.0])
    P = np.broadcast_to(np.diag([0.04, 0.09, 1e-4]), (n, 3, 3))
    f = np.exp(X @ c_true)
    err = rng.standard_normal((n, 3)) * np.sqrt(np.diagonal(P, axis1=1, axis2=2) * f[:, None])
    err[:60, :2] += 20.0  # 2 % lost fixes
    c = fit_cov_coef(err, P, X)
    assert c is not None
    assert abs(c[1] - c_true[1]) < 0.1 and abs(c[2] - c_true[2]) < 8.0
    v = nees(err, P * np.exp(X @ c)[:, None, None])
    assert abs(np.median(v) - CHI2_3_MEDIAN) < 1e-6
    good = np.hypot(err[:, 0], err[:, 1]) < 0.3
    sigma_fit = np.sqrt(0.13 * np.exp(X @ c))
    assert auc(-np.full(n, 0.36), good) == 0.5 and auc(-sigma_fit, good) > 0.7
    assert fit_cov_coef(err[:5], P[:5], X[:5]) is None


def test_correlation_frames_of_white_and_ar1_errors() -> None:
    rng = np.random.default_rng(4)
    assert correlation_frames(rng.normal(size=3000)) == pytest.approx(1.0, abs=0.15)
    a, x = 0.8, np.zeros(6000)  # AR(1): tau = (1 + a) / (1 - a) = 9 frames
    for k in range(1, len(x)):
        x[k] = a * x[k - 1] + rng.normal()
    assert 7.0 < correlation_frames(x) < 11.0
    gappy = x.copy()
    gappy[rng.uniform(size=len(x)) < 0.2] = np.nan  # frames without a fix
    assert 7.0 < correlation_frames(gappy) < 11.0
    assert correlation_frames([1.0, np.nan, 2.0]) is None
    assert correlation_frames(np.ones(50)) is None
