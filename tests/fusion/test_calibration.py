"""The fix calibration: a new fusion config with the scaled covariance, the argument unchanged;
the calibration file next to the checkpoint; clear errors for a bad file; the fit on fixes
with a known covariance scale."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.config import ConfigError, to_dict
from sibcl_fg.fusion.calibration import apply_calibration, calibration_path, fit_fix_calibration
from sibcl_fg.fusion.config import FixConfig, FusionConfig


def test_apply_calibration_returns_a_new_config_and_leaves_its_argument(tmp_path: Path) -> None:
    fusion = FusionConfig(fix=FixConfig(cov_scale=2.0))
    before = copy.deepcopy(to_dict(fusion))
    ckpt = tmp_path / "model.pt"
    calibration_path(ckpt).write_text(json.dumps({"cov_scale": 7.5}))
    for calibration in ("auto", str(calibration_path(ckpt))):
        new, info = apply_calibration(fusion, calibration, ckpt)
        assert new is not fusion and new.fix is not fusion.fix
        assert new.fix.cov_scale == 15.0 and info["effective_cov_scale"] == 15.0
        assert info == {"file": str(calibration_path(ckpt)), "cov_scale": 7.5,
                        "effective_cov_scale": 15.0, "factor_inflation": 1.0,
                        "online_factor_inflation": 1.0}  # fmt: skip
        assert to_dict(fusion) == before  # the argument is unchanged
        assert to_dict(new) == {**before, "fix": {**before["fix"], "cov_scale": 15.0}}


def test_no_calibration_keeps_the_config(tmp_path: Path) -> None:
    fusion = FusionConfig()
    assert apply_calibration(fusion, "", tmp_path / "model.pt") == (fusion, None)
    assert apply_calibration(fusion, "auto", None) == (fusion, None)
    assert apply_calibration(fusion, "auto", tmp_path / "model.pt") == (fusion, None)  # no file


def test_the_calibration_s_factor_inflation_unless_the_config_sets_one(tmp_path: Path) -> None:
    ckpt = tmp_path / "model.pt"
    calibration_path(ckpt).write_text(json.dumps({"cov_scale": 0.5, "factor_inflation": 8}))
    new, info = apply_calibration(FusionConfig(), "auto", ckpt)
    assert new.fix.factor_inflation == 8.0 and new.fix.inflation == 8.0
    assert info["factor_inflation"] == 8.0 and new.fix.cov_scale == 0.5
    own, info = apply_calibration(FusionConfig(fix=FixConfig(factor_inflation=2.0)), "auto", ckpt)
    assert own.fix.inflation == 2.0 and info["factor_inflation"] == 2.0
    assert FusionConfig().fix.inflation == 1.0  # no calibration: independent fixes


@pytest.mark.parametrize(
    "text",
    [
        "{}",
        "not json",
        '{"cov_scale": -1}',
        '{"cov_scale": "x"}',
        '{"cov_scale": 1, "factor_inflation": 0.5}',
        '{"cov_scale": 1, "factor_inflation": "many"}',
    ],
)
def test_a_bad_calibration_file_names_itself(tmp_path: Path, text: str) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(text)
    fusion = FusionConfig()
    with pytest.raises(ConfigError, match="bad.json"):
        apply_calibration(fusion, str(bad), None)
    assert fusion.fix.cov_scale == 1.0


def test_fit_recovers_a_known_scale() -> None:
    rng = np.random.default_rng(0)
    C = np.diag([0.04, 0.09, np.radians(0.5) ** 2])
    err = rng.multivariate_normal(np.zeros(3), 4.0 * C, size=400)
    res = fit_fix_calibration(err, np.broadcast_to(C, (400, 3, 3)))
    assert 3.2 < res["cov_scale"] < 4.8 and res["n_fixes"] == 400
    assert 1.9 < res["nees_median_scaled"] < 2.9 and res["inlier_fraction"] > 0.95
