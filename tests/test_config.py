"""Typed config loading: strict keys, types, overrides, saving."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml

from sibcl_fg.config import (
    ConfigError,
    from_dict,
    load_config,
    parse_overrides,
    save_config,
    to_dict,
)


@dataclass
class Inner:
    iterations: int = 20
    damping: float = 1e-3  # unitless
    robust: Literal["barron", "cauchy", "huber"] = "barron"


@dataclass
class Outer:
    name: str = "x"
    levels: tuple[int, ...] = (16, 4, 1)
    inner: Inner = field(default_factory=Inner)
    path: Path | None = None


def test_defaults_and_nested_values():
    cfg = from_dict(Outer, {"inner": {"iterations": 5}, "levels": [8, 2]})
    assert cfg.inner.iterations == 5
    assert cfg.inner.damping == 1e-3
    assert cfg.levels == (8, 2)


def test_unknown_key_raises_with_dotted_name():
    with pytest.raises(ConfigError, match=r"inner.*itrations"):
        from_dict(Outer, {"inner": {"itrations": 5}})
    with pytest.raises(ConfigError, match="unknown config key"):
        from_dict(Outer, {"nme": "y"})


def test_wrong_types_raise():
    with pytest.raises(ConfigError, match="inner.iterations"):
        from_dict(Outer, {"inner": {"iterations": "many"}})
    with pytest.raises(ConfigError, match="inner.robust"):
        from_dict(Outer, {"inner": {"robust": "l2"}})
    with pytest.raises(ConfigError, match="inner.iterations"):
        from_dict(Outer, {"inner": {"iterations": True}})


def test_int_accepted_for_float():
    assert from_dict(Inner, {"damping": 1}).damping == 1.0


def test_exponent_without_dot_is_a_float():
    # YAML 1.1 parses `2e-4` as a string; the override must still work
    assert load_config(Outer, None, ["inner.damping=2e-4"]).inner.damping == 2e-4
    with pytest.raises(ConfigError, match="inner.damping"):
        load_config(Outer, None, ["inner.damping=fast"])


def test_overrides_parse_yaml_scalars():
    assert parse_overrides(["inner.iterations=3", "levels=[4, 1]", "name=abc"]) == {
        "inner": {"iterations": 3},
        "levels": [4, 1],
        "name": "abc",
    }
    with pytest.raises(ConfigError, match="key=value"):
        parse_overrides(["novalue"])


def test_load_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: from_file\ninner:\n  iterations: 7\n")
    cfg = load_config(Outer, path, ["inner.damping=0.5"])
    assert (cfg.name, cfg.inner.iterations, cfg.inner.damping) == ("from_file", 7, 0.5)
    bad = tmp_path / "bad.yaml"
    bad.write_text("inner:\n  bogus: 1\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*bogus"):
        load_config(Outer, bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(Outer, tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(Outer, tmp_path / "list.yaml")


def test_save_round_trip(tmp_path):
    cfg = from_dict(Outer, {"path": "/a/b", "inner": {"robust": "huber"}})
    out = save_config(cfg, tmp_path / "run")
    loaded = yaml.safe_load(out.read_text())
    assert loaded == to_dict(cfg)
    assert from_dict(Outer, loaded) == cfg
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_changed_keys_flattens_ignores_and_fills_from_defaults() -> None:
    from sibcl_fg.config import changed_keys, flat_dict

    assert flat_dict({"a": {"b": (1, 2)}, "c": 3}) == {"a.b": [1, 2], "c": 3}
    saved = {"model": {"lr": 1e-3, "sizes": [4, 8]}, "epochs": 5}
    given = {"model": {"lr": 3e-4, "sizes": (4, 8), "new": 0}, "epochs": 9}
    assert changed_keys(saved, given) == [("epochs", 5, 9), ("model.lr", 1e-3, 3e-4),
                                          ("model.new", None, 0)]  # fmt: skip
    assert changed_keys(saved, given, ignore=("epochs", "model.new")) == [("model.lr", 1e-3, 3e-4)]
    assert changed_keys(saved, given, ("epochs",), defaults={"model": {"new": 0}}) == [
        ("model.lr", 1e-3, 3e-4)
    ]
