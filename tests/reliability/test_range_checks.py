"""Numbers out of range are refused where the config is loaded, naming the dotted key, instead
of giving results that look fine but are nonsense."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app
from sibcl_fg.config import ConfigError, check_range, from_dict


def _cli(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.output + ("" if res.exception is None else str(res.exception))


# --------------------------------------------------------------------------- smooth
@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.solver.iterations=-5", "model.solver.iterations: must be >= 1, got -5"),
        ("model.solver.iterations=0", "model.solver.iterations: must be >= 1, got 0"),
        ("kiss.max_range_m=-5", "kiss.max_range_m: must be > 0, got -5.0"),
        ("kiss.min_range_m=200", "kiss.min_range_m: must be < max_range_m (100)"),
        ("fusion.fix.cov_scale=-4", "fusion.fix.cov_scale: must be > 0, got -4.0"),
        ("fusion.fix.cov_scale=.nan", "fusion.fix.cov_scale: must be > 0, got nan"),
        ("stop=-1", "stop: must be >= 0 (or null), got -1"),
        ("stop=0", "stop: must be > start (0), got 0"),
        ("start=-2", "start: must be >= 0, got -2"),
        ("step=0", "step: must be >= 1, got 0"),
        ("fix_outlier_fraction=7", "fix_outlier_fraction: must be >= 0 and <= 1, got 7.0"),
        ("fix_outlier_fraction=-0.1", "fix_outlier_fraction: must be >= 0 and <= 1, got -0.1"),
    ],
)
def test_smooth_config_range_checks(override: str, message: str) -> None:
    from sibcl_fg.sequential import load_smooth_config

    with pytest.raises(ConfigError) as err:
        load_smooth_config(None, [override])
    assert str(err.value).startswith(f"smooth config: {message}")


def test_smooth_config_accepts_values_in_range(tmp_path: Path) -> None:
    from sibcl_fg.sequential import load_smooth_config

    cfg = load_smooth_config(None, ["stop=10", "start=3", "step=2", "fix_outlier_fraction=1",
                                    "kiss.max_range_m=50", "fusion.fix.cov_scale=0.5",
                                    "model.solver.iterations=1"])  # fmt: skip
    assert (cfg.stop, cfg.step, cfg.kiss.max_range_m, cfg.fusion.fix.cov_scale) == (10, 2, 50, 0.5)
    assert load_smooth_config(None, ["stop=null"]).stop is None


def test_smooth_config_file_names_file_and_key(tmp_path: Path) -> None:
    from sibcl_fg.sequential import load_smooth_config

    path = tmp_path / "smooth.yaml"
    path.write_text("kiss:\n  max_range_m: -5\n")
    with pytest.raises(ConfigError, match=rf"^{path}: smooth config: kiss\.max_range_m: must be"):
        load_smooth_config(path)


def test_smooth_command_refuses_before_reading_data(tmp_path: Path) -> None:
    code, text = _cli("smooth", "--data", str(tmp_path / "none"), "--drive", "d",
                      "--out", str(tmp_path / "out"), "kiss.max_range_m=-5")  # fmt: skip
    assert code != 0 and "kiss.max_range_m: must be > 0" in text
    assert not (tmp_path / "out").exists()


def test_demo_checks_its_smooth_settings_first() -> None:
    from sibcl_fg.demo import DemoConfig

    with pytest.raises(ConfigError, match=r"^smooth\.kiss\.max_range_m: must be > 0"):
        DemoConfig(smooth={"kiss": {"max_range_m": -5}})
    with pytest.raises(ConfigError, match=r"^smooth\.fix_outlier_fraction: must be"):
        DemoConfig(smooth={"fix_outlier_fraction": 7})


# --------------------------------------------------------------------------- evaluate / train
@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("max_frames=-1", "max_frames: must be >= 1 (or null), got -1"),
        ("max_frames=0", "max_frames: must be >= 1 (or null), got 0"),
        ("model.solver.iterations=-5", "model.solver.iterations: must be >= 1, got -5"),
    ],
)
def test_evaluate_command_range_checks(override: str, message: str, tmp_path: Path) -> None:
    split = tmp_path / "split.txt"
    split.write_text("2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n")
    code, text = _cli("evaluate", "--data", str(tmp_path), "--split", str(split),
                      "--out", str(tmp_path / "out"), override)  # fmt: skip
    assert code != 0 and message in text
    assert not (tmp_path / "out").exists()


def test_train_command_checks_solver_iterations(tmp_path: Path) -> None:
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model:\n  solver:\n    iterations: -5\n")
    code, text = _cli("train", "--config", str(cfg), "--out", str(tmp_path / "out"))
    assert code != 0 and f"{cfg}: model.solver.iterations: must be >= 1, got -5" in text
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- synth
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--drives", "0"], "--drives: must be >= 1, got 0"),
        (["--frames", "0"], "--frames: must be >= 1, got 0"),
        (["--frames", "-5"], "--frames: must be >= 1, got -5"),
        (["--size", "-50"], "--size: must be > 0 m, got -50.0"),
        (["--size", "nan"], "--size: must be > 0 m, got nan"),
        (["--margin", "-1"], "--margin: must be >= 0 m, got -1.0"),
    ],
)
def test_synth_refuses_non_positive_sizes(args: list[str], message: str, tmp_path: Path) -> None:
    out = tmp_path / "world"
    code, text = _cli("synth", "--out", str(out), *args)
    assert code == 2 and message in text
    assert not out.exists()


# --------------------------------------------------------------------------- the helpers
@dataclass
class _Leaf:
    n: int = 1

    def __post_init__(self) -> None:
        check_range("n", self.n, ge=1)


@dataclass
class _Mid:
    leaf: _Leaf = field(default_factory=_Leaf)


@dataclass
class _Top:
    mid: _Mid = field(default_factory=_Mid)


def test_nested_checks_name_the_full_dotted_key() -> None:
    with pytest.raises(ConfigError, match=r"^mid\.leaf\.n: must be >= 1, got 0$"):
        from_dict(_Top, {"mid": {"leaf": {"n": 0}}})
    with pytest.raises(ConfigError, match=r"^n: must be >= 1, got 0$"):
        _Leaf(0)
    with pytest.raises(ConfigError, match=r"^x: must be > 0 and <= 2 \(or null\), got inf$"):
        check_range("x", float("inf"), gt=0, le=2, none_ok=True)
    check_range("x", None, gt=0, none_ok=True)
