"""The `sibcl-fg` command line.

Sub-commands import their heavy dependencies (torch, gtsam, kiss_icp) inside the command body,
so `sibcl-fg --help` stays fast.
"""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from sibcl_fg import __version__
from sibcl_fg.cli_checks import (
    check_model,
    check_option,
    check_synth_args,
    check_world,
    out_dir,
    update_latest,
)
from sibcl_fg.errors import EXPECTED_ERRORS

app = typer.Typer(
    name="sibcl-fg",
    help="Satellite-image based cross-view vehicle localization (SIBCL) fused with LiDAR "
    "odometry in GTSAM.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

log = logging.getLogger("sibcl_fg")

EXIT_ERROR = 2
"""Exit status of an expected error (bad input: a config, data, checkpoint or output folder)."""
PLOT_MAX_DPI = 1000.0
"""The finest ``plot --dpi`` (a figure is then ~10000 px wide; the demo's ``plot_dpi`` too)."""
_state = {"verbose": False}


def _overrides(what: str, example: str) -> typer.models.ArgumentInfo:
    """The ``key=value`` overrides argument of a command."""
    return typer.Argument(None, help=f"{what} overrides key=value, e.g. {example}.")


def _is_expected(err: BaseException) -> bool:
    """True for the errors of bad input, which name the file or key (no traceback needed)."""
    if isinstance(err, OSError) and err.filename is not None:
        return True  # a file that cannot be read or written (named)
    return isinstance(err, EXPECTED_ERRORS)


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
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="Debug logging, and the traceback of an error."
    ),
) -> None:
    """Satellite-image based cross-view localization."""
    _state["verbose"] = verbose
    _setup_logging(verbose)


@app.command()
def demo(
    overrides: list[str] = _overrides("Demo config", "smooth.sample.n_points=2000 seed=302"),
    data: Path = typer.Option(
        None,
        "--data",
        help="Dataset root of the drive (default data/demo/<style>_<seed>: "
        "data/demo/suburb_301); a synthetic world is generated there unless its world.json "
        "matches (style, seed, 1 drive, size, enough frames) or --drive is given.",
    ),
    frames: int = typer.Option(300, "--frames", help="Frames of the drive (10 Hz)."),
    drive: str = typer.Option(
        None, "--drive", help="<date>_drive_<NNNN>_sync of --data, used as it is (no generation)."
    ),
    checkpoint: Path = typer.Option(
        None, "--checkpoint", help="SIBCL model (default: the bundled one)."
    ),
    out: Path = typer.Option(
        Path("outputs/demo"), "--out", help="Output folder: OUT/<timestamp>/, OUT/latest."
    ),
) -> None:
    """The main job: a synthetic drive in an unseen town, localized by KISS-ICP, single-frame
    SIBCL and their GTSAM fusion (online and offline); prints the comparison table and writes
    OUT/<timestamp>/ (runs, summary.json, table.csv, plots/, report.html)."""
    from rich.console import Console

    from sibcl_fg.demo import load_demo_config, run_demo
    from sibcl_fg.eval.metrics import print_table
    from sibcl_fg.eval.runs import print_rows

    cfg = load_demo_config(
        None,
        list(overrides or []),
        data=str(data) if data else None,
        frames=frames,
        drive=drive,
        checkpoint=str(checkpoint) if checkpoint else None,
    )
    summary = run_demo(cfg, out)
    console = Console()
    if not console.is_terminal:  # a log file or a pipe: do not squeeze the columns
        console = Console(width=max(console.width, 230))
    print_rows(summary["table"]["rows"], summary["title"], summary["caption"], console)
    t1 = summary["table_i"]
    rows = {"noisy prior": t1["initial"], "single-frame SIBCL": t1} if "initial" in t1 else {
        "single-frame SIBCL": t1}  # fmt: skip
    print_table(rows, "Table I (single-frame run: per-frame priors +-10 m, +-30 deg)", console)
    wall = summary["wall_s"]
    typer.echo(
        f"demo took {wall['total_s']:.0f} s ("
        + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in wall.items() if k != "total_s")
        + ")"
    )
    typer.echo(f"report: {summary['report']}")


@app.command()
def plot(
    run: Path = typer.Option(
        ..., "--run", help="A demo folder (OUT/<timestamp> or OUT/latest) or a smooth folder."
    ),
    dpi: float = typer.Option(110.0, "--dpi", help="Resolution of the PNGs."),
) -> None:
    """Redraw the plots (RUN/plots/*.png) and RUN/report.html from a saved demo or smooth
    folder; prints its table."""
    from sibcl_fg.eval.runs import print_rows, redraw

    check_option("--dpi", dpi, gt=0, le=PLOT_MAX_DPI)
    res = redraw(run, dpi=dpi)
    print_rows(res["rows"], res["title"], res["caption"])
    typer.echo(f"wrote {len(res['plots']) + len(res['frame_plots'])} plots and {res['report']}")


@app.command()
def synth(
    town: str = typer.Option("suburb", help="Town style: downtown, suburb or rural."),
    seed: int = typer.Option(0, help="World seed (town, drives, sensors)."),
    drives: int = typer.Option(2, help="Drives in the town (the last one is test1)."),
    frames: int = typer.Option(300, help="Frames per drive (10 Hz)."),
    size: float = typer.Option(500.0, help="Side of the town core (m)."),
    margin: float = typer.Option(None, help="Fields around the core on each side (m)."),
    test_town: str = typer.Option(
        None, "--test-town", help="Style of a second town (seed + 1000) for test2_files.txt."
    ),
    out: Path = typer.Option(Path("outputs/synth"), help="Output folder (new or empty)."),
    misregister: str = typer.Option(
        None,
        help="Shift the main town's imagery in a rectangle of its local frame against the "
        "world: 'east0,north0,east1,north1,shift_east,shift_north' (m), e.g. '-20,-20,40,60,2,0'.",
    ),
    force: bool = typer.Option(
        False, "--force", help="Write into a non-empty OUT (its files are overwritten)."
    ),
) -> None:
    """Generate a synthetic world in the KITTI raw / KITTI-CVL / XYZ-tile layouts.

    OUT holds the file INCOMPLETE until the world is completely written; the commands that
    read a world refuse a folder holding it.

    Dates: each town gets the folder `2030_01_<DD>`, DD = 1 + (seed + 7 * style) % 28 (style
    0 downtown, 1 suburb, 2 rural). Re-running with the same arguments gives the same bytes.
    """
    from tqdm import tqdm

    from sibcl_fg.synth.export import synthesize

    options = check_synth_args(town, test_town, seed, drives, frames, size, margin, out,
                               misregister, force)  # fmt: skip
    bar = tqdm(total=0, unit="frame", desc="synth", disable=None)

    def on_total(n: int) -> None:
        bar.total = n
        bar.refresh()

    doc = synthesize(
        out,
        style=town,
        seed=seed,
        n_drives=drives,
        frames=frames,
        size_m=size,
        test_style=test_town,
        margin_m=margin,
        options=options,
        progress=bar.update,
        on_total=on_total,
    )
    bar.close()
    counts = doc["splits"]["counts"]
    typer.echo(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


@app.command()
def train(
    overrides: list[str] = _overrides("Config", "batch_size=2 optim.lr=1e-4"),
    config: Path = typer.Option(
        None,
        "--config",
        "-c",
        help="Training config YAML (default with --resume: OUT/config.yaml).",
    ),
    out: Path = typer.Option(..., "--out", help="Output folder (log, checkpoints, config)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/last.pt."),
    force: bool = typer.Option(
        False, "--force", help="Replace a run already in OUT (without --resume: refused)."
    ),
) -> None:
    """Train SIBCL (Adam, checkpoints, best model on the validation split); runs under torchrun.

    Writes OUT/config.yaml, OUT/log.jsonl (JSON lines), OUT/last.pt and OUT/best.pt.
    Several processes: python -m torch.distributed.run --nproc_per_node N -m sibcl_fg.cli
    train ... (DistributedDataParallel; gloo on CPU, nccl on GPU).
    """
    import os

    from sibcl_fg.train import load_train_config
    from sibcl_fg.train import train as run_train

    if config is None:
        if resume and (out / "config.yaml").is_file():
            config = out / "config.yaml"
        else:
            raise typer.BadParameter("--config is required (except with --resume of a run)")
    cfg = load_train_config(config, list(overrides or []))
    check_model(cfg.model, config)
    check_world(Path(cfg.data.root))
    summary = run_train(cfg, out, resume=resume, force=force)
    if int(os.environ.get("RANK", "0")) == 0:
        typer.echo(
            f"stopped ({summary['stopped']}) at step {summary['step']}; "
            f"last: {summary['last']}; best: {summary['best']}"
        )


@app.command()
def evaluate(
    overrides: list[str] = _overrides("Eval config", "batch_size=4 model.solver.iterations=10"),
    data: Path = typer.Option(..., "--data", help="Dataset root (KITTI-CVL layout)."),
    split: Path = typer.Option(
        ..., "--split", help="Split file: one frame a line, offsets optional."
    ),
    checkpoint: Path = typer.Option(
        None, "--checkpoint", help="Model checkpoint (default: the bundled sibcl_default.pt)."
    ),
    init_seed: int = typer.Option(0, "--init-seed", help="Seed of the sampled initial poses."),
    init_lateral: float = typer.Option(
        None, "--init-lateral", help="Half-width of the sampled lateral prior offset (m; 10)."
    ),
    init_longitudinal: float = typer.Option(
        None, "--init-longitudinal", help="Half-width of the longitudinal offset (m; 10)."
    ),
    init_yaw: float = typer.Option(
        None, "--init-yaw", help="Half-width of the sampled yaw offset (deg; 30)."
    ),
    out: Path = typer.Option(
        None, "--out", help="Output folder (default: outputs/evaluate/<timestamp>, + latest)."
    ),
) -> None:
    """Evaluate a model on a split: DIR/metrics.json, DIR/per_frame.csv, the Table I row.

    Split lines with three offsets use them; lines without get initial poses drawn with
    --init-seed. Under torchrun the frames are sharded across the processes.
    """
    from sibcl_fg.config import check_nested_range, parse_overrides
    from sibcl_fg.data.sampling import MAX_INIT_OFFSET_M
    from sibcl_fg.evaluate import evaluate as run_evaluate

    for hint, value in (("--init-lateral", init_lateral),
                        ("--init-longitudinal", init_longitudinal)):  # fmt: skip
        check_option(hint, value, ge=0)
        # the bound of sample.init.lateral_m / longitudinal_m; apart: the ">= 0" message stays
        check_option(hint, value, le=MAX_INIT_OFFSET_M)
    check_option("--init-yaw", init_yaw, ge=0, le=180)
    given = parse_overrides(list(overrides or []))
    check_nested_range(given, "max_frames", ge=1, none_ok=True)
    check_model(given.get("model") or {}, None)
    check_world(data)
    out, base = out_dir(out, "evaluate")
    run_evaluate(
        data,
        split,
        checkpoint,
        init_seed,
        out,
        overrides=list(overrides or []),
        init_lateral_m=init_lateral,
        init_longitudinal_m=init_longitudinal,
        init_yaw_deg=init_yaw,
    )
    update_latest(base, out)


@app.command()
def smooth(
    overrides: list[str] = _overrides("Config", "fusion.fix.cov_scale=4 stop=200"),
    data: Path = typer.Option(..., "--data", help="Dataset root (raw_data/ and tiles/)."),
    drive: str = typer.Option(..., "--drive", help="<date>_drive_<NNNN>_sync."),
    checkpoint: Path = typer.Option(
        None, "--checkpoint", help="SIBCL model (default: the bundled one)."
    ),
    mode: str = typer.Option("offline", "--mode", help="odometry | single | online | offline."),
    config: Path = typer.Option(None, "--config", "-c", help="Smooth config YAML."),
    out: Path = typer.Option(
        None, "--out", help="Output folder (default: outputs/smooth/<timestamp>, + latest)."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Go on from OUT/progress.npz, left by a killed run of OUT."
    ),
) -> None:
    """Sequential localization of one drive: KISS-ICP odometry + SIBCL fixes fused in GTSAM.

    Writes OUT/trajectory.csv, frames.csv, trajectory_kitti.txt, trajectory_tum.txt,
    summary.json and config.yaml. Every checkpoint_every_frames frames (200) the progress
    is saved in OUT/progress.npz; --resume with the same config goes on from it. OUT holds
    the file INCOMPLETE until the run is complete.
    """
    import json

    from sibcl_fg.sequential import load_smooth_config
    from sibcl_fg.sequential import smooth as run_smooth

    cfg = load_smooth_config(
        config,
        list(overrides or []),
        root=str(data),
        drive=drive,
        mode=mode,
        checkpoint=str(checkpoint) if checkpoint else None,
    )
    check_world(Path(cfg.root))
    if resume and out is None:
        raise typer.BadParameter("--resume needs the --out of the interrupted run")
    out, base = out_dir(out, "smooth")
    summary = run_smooth(cfg, out, resume=resume)
    update_latest(base, out)
    m = summary["metrics"]
    typer.echo(
        json.dumps(
            {
                "mode": summary["mode"],
                "n_frames": summary["n_frames"],
                "fixes": summary["fixes"],
                "position_median_m": m["position_m"]["median"],
                "position_p95_m": m["position_m"]["p95"],
                "yaw_median_deg": m["yaw_deg"]["median"],
                "ate_rmse_m": m["ate_rmse_m"],
                "frames_per_s": summary["frames_per_s"],
            },
            indent=2,
        )
    )


@app.command()
def drift(
    gt: Path = typer.Option(..., "--gt", help="Ground-truth trajectory (KITTI or TUM)."),
    est: list[Path] = typer.Option(..., "--est", help="Estimated trajectory (repeatable)."),
    align: bool = typer.Option(False, "--align", help="Umeyama-align each estimate first."),
    fmt: str = typer.Option("auto", "--format", help="auto | kitti | tum."),
    out: Path = typer.Option(None, "--out", help="Write the JSON report here."),
) -> None:
    """Compare KITTI- or TUM-format trajectories (what evo reads): ATE, RPE, drift."""
    import json

    from sibcl_fg.eval.report import table_markdown
    from sibcl_fg.eval.trajectory import DRIFT_COLUMNS, drift_report
    from sibcl_fg.io import atomic_write_text

    if fmt.lower() not in ("auto", "kitti", "tum"):
        raise typer.BadParameter(f"expected auto, kitti or tum, got {fmt!r}", param_hint="--format")
    if out is not None and out.is_dir():
        raise typer.BadParameter(f"{out} is a folder, not a JSON file", param_hint="--out")
    report, rows = drift_report(gt, list(est), align=align, fmt=fmt)
    typer.echo(table_markdown(DRIFT_COLUMNS, rows))
    if out is not None:
        atomic_write_text(out, json.dumps(report, indent=2, default=float) + "\n")


@app.command()
def calibrate(
    run: list[Path] = typer.Option(..., "--run", help="A smooth output folder (repeatable)."),
    out: Path = typer.Option(..., "--out", help="Calibration JSON (e.g. <checkpoint>_calib.json)."),
) -> None:
    """Fit the covariance scale of the SIBCL fixes on smooth runs (mode single, validation
    drives) so that their NEES is consistent; `smooth` reads it next to the checkpoint."""
    import json

    from sibcl_fg.io import atomic_write_text
    from sibcl_fg.sequential.calibrate import calibrate_fixes

    result = calibrate_fixes(list(run), finished=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    typer.echo(json.dumps(result, indent=2))


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: an expected error (bad input) prints one line
    ``sibcl-fg: error: <message>`` and exits with :data:`EXIT_ERROR` (2), its traceback only
    with ``--verbose``; bad options exit 2 with typer's usage message; anything else is a bug
    and shows its traceback."""
    import traceback

    _state["verbose"] = False
    try:
        app(args=argv, prog_name="sibcl-fg")
    except KeyboardInterrupt:
        typer.echo("sibcl-fg: interrupted", err=True)
        raise SystemExit(130) from None
    except Exception as err:
        if not _is_expected(err):
            raise
        if _state["verbose"]:
            traceback.print_exc()
        typer.echo(f"sibcl-fg: error: {err}", err=True)
        raise SystemExit(EXIT_ERROR) from None


if __name__ == "__main__":
    main()
