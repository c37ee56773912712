"""The fusion configs load through the project's strict YAML config loader."""

from __future__ import annotations

import pytest

from sibcl_fg.config import ConfigError, from_dict
from sibcl_fg.fusion import FusionConfig


def test_fusion_config_from_dict_is_strict_and_typed():
    cfg = from_dict(
        FusionConfig, {"odom": {"sigma_xy_m": 0.05}, "fix": {"robust": "huber", "cov_scale": 3}}
    )
    assert cfg.odom.sigma_xy_m == 0.05 and cfg.odom.cv_sigma_xy_m == 2.0
    assert cfg.fix.robust == "huber" and cfg.fix.cov_scale == 3.0
    with pytest.raises(ConfigError, match="fix"):
        from_dict(FusionConfig, {"fix": {"bogus": 1}})
    with pytest.raises(ConfigError, match="isam_relinearize_skip"):
        from_dict(FusionConfig, {"isam_relinearize_skip": "often"})
