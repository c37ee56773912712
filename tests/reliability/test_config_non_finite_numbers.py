"""No config key takes NaN or inf: ``from_dict`` refuses one (in a number or inside a list),
naming the full dotted key, after the config's own range checks (which keep their message).
Before, keys without a range check took them silently (``fusion.odom.sigma_xy_m=.nan``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from sibcl_fg.config import ConfigError, from_dict, load_config
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.fusion.config import FusionConfig


@dataclass
class _Inner:
    scale: float = 1.0
    pairs: list[list[float]] = field(default_factory=list)


@dataclass
class _Outer:
    inner: _Inner = field(default_factory=_Inner)
    limit: float | None = None
    gains: tuple[float, float] = (1.0, 2.0)
    extra: dict = field(default_factory=dict)  # free-form: checked where it is used


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"inner": {"scale": float("nan")}}, "inner.scale"),
        ({"inner": {"pairs": [[0.0, 1.0], [2.0, float("inf")]]}}, r"inner.pairs\[1\]\[1\]"),
        ({"limit": float("-inf")}, "limit"),
        ({"gains": [1.0, float("nan")]}, r"gains\[1\]"),
    ],
)
def test_non_finite_numbers_are_refused(data: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{key}: must be a finite number, got -?(nan|inf)$"):
        from_dict(_Outer, data)


def test_finite_numbers_and_free_form_sections_pass() -> None:
    cfg = from_dict(_Outer, {"inner": {"scale": 1e12, "pairs": [[-1.0, 0.0]]}, "limit": None,
                             "extra": {"x": float("nan")}})  # fmt: skip
    assert cfg.inner.scale == 1e12 and cfg.limit is None


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("odom.sigma_xy_m=.nan", "odom.sigma_xy_m"),
        ("odom.cv_sigma_yaw_deg=.inf", "odom.cv_sigma_yaw_deg"),
        ("isam_relinearize_threshold=-.inf", "isam_relinearize_threshold"),
    ],
)
def test_fusion_keys_refuse_non_finite_numbers(override: str, key: str) -> None:
    # these keys have their own range checks now; either message names the key and the value
    with pytest.raises(ConfigError, match=rf"^{key}: must be .*, got -?(nan|inf)$"):
        load_config(FusionConfig, None, [override])


def test_a_config_s_own_check_keeps_its_message() -> None:
    with pytest.raises(ConfigError, match=r"^fix\.cov_scale: must be > 0, got nan"):
        load_config(FusionConfig, None, ["fix.cov_scale=.nan"])
    with pytest.raises(ConfigError, match=r"^init\.yaw_deg: must be >= 0 and <= 180, got inf"):
        from_dict(SampleConfig, {"init": {"yaw_deg": float("inf")}})
    with pytest.raises(ConfigError, match=r"^max_depth_m: must be a finite number, got inf"):
        from_dict(SampleConfig, {"max_depth_m": float("inf")})
