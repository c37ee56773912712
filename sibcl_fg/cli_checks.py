"""Checks and folders of the `sibcl-fg` commands: ``--out`` folders, option ranges, worlds.

Kept apart from :mod:`sibcl_fg.cli` (the commands themselves) so that the command module stays
a readable list of commands. Nothing heavy is imported at module level (``--help`` stays fast).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import typer

log = logging.getLogger("sibcl_fg")

SYNTH_MAX_DRIVES = 100
SYNTH_MAX_FRAMES = 100_000
"""Frames of one generated drive at most (2.8 hours at 10 Hz, ~250 GB of images and scans)."""
SYNTH_MAX_SIZE_M = 2000.0
SYNTH_MAX_MARGIN_M = 500.0
"""m: the largest town core and fields of ``synth`` (its rasters grow with the square of the
side: 0.1 m ground cells)."""
RUN_FILES = {
    "evaluate": ("metrics.json", "per_frame.csv"),
    "smooth": ("summary.json", "frames.csv", "trajectory.csv", "progress.npz", "INCOMPLETE"),
}
"""Files that make an ``--out`` folder an earlier run of the same command (a rerun replaces
it)."""


def check_out(out: Path, command: str) -> None:
    """Refuse an ``--out`` folder holding another kind of run (a training, a smooth run for
    ``evaluate``, ...): writing there would replace its ``config.yaml``."""
    from sibcl_fg.errors import OutputError

    if not (out / "config.yaml").is_file():
        return
    if any((out / name).exists() for name in RUN_FILES[command]):
        return
    raise OutputError(
        f"{out}: holds the config.yaml of another run (not a {command} run); choose another --out"
    )


def out_dir(out: Path | None, command: str) -> tuple[Path, Path | None]:
    """``out`` (refused when it holds another kind of run: :func:`check_out`), or a new
    ``outputs/<command>/<timestamp>/`` (and its base for ``latest``)."""
    if out is not None:
        check_out(out, command)
        return out, None
    from sibcl_fg.io import timestamped_dir

    base = Path("outputs") / command
    return timestamped_dir(base), base


def update_latest(base: Path | None, out: Path) -> None:
    if base is not None:
        from sibcl_fg.io import update_latest

        update_latest(base, out)


def check_model(model: object, path: Path | None) -> None:
    """Range checks of the model settings a command takes (``model.solver.iterations``)."""
    from sibcl_fg.config import ConfigError, check_nested_range

    try:
        check_nested_range(model, "solver.iterations", "model", ge=1)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}" if path is not None else str(err)) from err


def check_option(hint: str, value: float | None, **bounds: float) -> None:
    """Refuse an option's value that is not a finite number within ``bounds`` (``ge``, ``gt``,
    ``le`` of :func:`sibcl_fg.config.check_range`) as a bad option naming it; None passes."""
    from sibcl_fg.config import ConfigError, check_range

    if value is None:
        return
    try:
        check_range(hint, value, **bounds)
    except ConfigError as err:
        raise typer.BadParameter(str(err).removeprefix(f"{hint}: "), param_hint=hint) from None


def check_world(root: Path) -> None:
    """Refuse a dataset root that a killed or failed ``synth`` left (it holds INCOMPLETE)."""
    from sibcl_fg.io import refuse_incomplete

    refuse_incomplete(root)


def check_synth_args(
    town: str,
    test_town: str | None,
    seed: int,
    drives: int,
    frames: int,
    size: float,
    margin: float | None,
    out: Path,
    misregister: str | None,
    force: bool,
) -> Any:
    """Refuse bad ``synth`` options (naming the option) and a non-empty ``--out`` without
    ``--force``; returns the export options (None: the defaults)."""
    from sibcl_fg.synth.world import TOWN_STYLES

    for style in (town, test_town):
        if style is not None and style not in TOWN_STYLES:
            raise typer.BadParameter(f"unknown town style {style!r}; use one of {TOWN_STYLES}")
    for hint, value, ok, want in (
        ("--seed", seed, seed >= 0, ">= 0"),
        ("--drives", drives, drives >= 1, ">= 1"),
        ("--drives", drives, drives <= SYNTH_MAX_DRIVES, f"<= {SYNTH_MAX_DRIVES}"),
        ("--frames", frames, frames >= 1, ">= 1"),
        ("--frames", frames, frames <= SYNTH_MAX_FRAMES, f"<= {SYNTH_MAX_FRAMES}"),
        ("--size", size, size > 0 and size != float("inf"), "> 0 m"),
        ("--size", size, size <= SYNTH_MAX_SIZE_M, f"<= {SYNTH_MAX_SIZE_M:g} m"),
        ("--margin", margin, margin is None or 0 <= margin < float("inf"), ">= 0 m"),
        ("--margin", margin, margin is None or margin <= SYNTH_MAX_MARGIN_M,
         f"<= {SYNTH_MAX_MARGIN_M:g} m"),
    ):  # fmt: skip
        if not ok:
            raise typer.BadParameter(f"must be {want}, got {value}", param_hint=hint)
    options = None
    if misregister is not None:
        from dataclasses import astuple

        from sibcl_fg.synth.export import ExportOptions
        from sibcl_fg.synth.misregister import Misregistration

        try:
            parts = [float(x) for x in misregister.split(",")]
            m = Misregistration.parse(parts)
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint="--misregister") from None
        options = ExportOptions(misregister=astuple(m))
    if out.exists() and not out.is_dir():
        raise typer.BadParameter(f"{out} exists and is not a folder", param_hint="--out")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise typer.BadParameter(
                f"{out} is not empty; choose a new folder, or --force to write into it",
                param_hint="--out",
            )
        log.warning("--force: writing into the non-empty folder %s", out)
    return options


__all__ = [
    "RUN_FILES",
    "check_model",
    "check_option",
    "check_out",
    "check_synth_args",
    "check_world",
    "out_dir",
    "update_latest",
]
