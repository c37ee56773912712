"""The `sibcl-fg` command line.

Sub-commands import their heavy dependencies (torch, gtsam, kiss_icp) inside the command body,
so `sibcl-fg --help` stays fast.
"""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from sibcl_fg import __version__

app = typer.Typer(
    name="sibcl-fg",
    help="Satellite-image based cross-view vehicle localization (SIBCL) fused with LiDAR "
    "odometry in GTSAM.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

log = logging.getLogger("sibcl_fg")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"sibcl-fg {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version."
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging."),
) -> None:
    """Satellite-image based cross-view localization."""
    _setup_logging(verbose)


@app.command()
def demo(
    out: Path = typer.Option(Path("outputs/demo"), help="Output folder."),
) -> None:
    """Run the main job on the embedded synthetic default (what exists of it so far)."""
    from sibcl_fg.demo import run_demo

    run_demo(out)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
