"""The KITTI-CVL dataset config refuses numbers that give nonsense or a traceback later: a
negative split-offset scale (priors mirrored without a word), a zoom no slippy map has, a
tile scale of 0 (a division by zero), an empty tile cache, ``max_frames`` below 1."""

from __future__ import annotations

import pytest

from sibcl_fg.config import ConfigError
from sibcl_fg.data.kitti import KittiCVLConfig
from sibcl_fg.data.registry import make_dataset


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("offset_scale", [-20.0, 20.0, 10.0], "offset_scale[0]: must be >= 0, got -20.0"),
        ("zoom", 99, "zoom: must be >= 0 and <= 23, got 99"),
        ("scale", 0, "scale: must be >= 1 and <= 4, got 0"),
        ("cache_tiles", 0, "cache_tiles: must be >= 1, got 0"),
        ("max_frames", 0, "max_frames: must be >= 1 (or null), got 0"),
    ],
)
def test_kitti_cvl_config_range_checks(key: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        make_dataset("kitti", {"root": "/nonexistent", key: value})
    assert str(err.value) == f"dataset 'kitti': {message}"


def test_kitti_cvl_config_accepts_the_defaults_and_zero_offsets() -> None:
    cfg = KittiCVLConfig(offset_scale=(0.0, 20.0, 10.0), max_frames=None, zoom=18, scale=1)
    assert cfg.offset_scale[0] == 0.0 and cfg.cache_tiles == 64
