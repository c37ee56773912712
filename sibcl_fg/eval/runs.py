"""Results of saved ``sibcl-fg smooth`` runs and demo folders: the comparison table, the plots
and the self-contained report, all redrawn from the files (``sibcl-fg plot --run DIR``).

A *demo folder* (``sibcl-fg demo``) holds the smooth runs ``odometry/``, ``single/`` and
``offline/``, ``summary.json`` (``"kind": "sibcl-fg demo"``, the table as JSON),
``table.csv``, ``config.yaml``, ``plots/`` and ``report.html``. A *smooth folder* holds one
run (``frames.csv``, ``summary.json``, ``config.yaml``); :func:`redraw` writes its plots to
``DIR/plots/`` and its report to ``DIR/report.html``.

Methods (rows of the table, lines of the plots):

* ``noisy prior``: the paper's prior sampled per frame (+-10 m, +-30 deg) of the single run;
* ``KISS-ICP only``: mode odometry (dead reckoning from frame 0's prior);
* ``single-frame SIBCL``: mode single (the fix; the prior where the solver failed);
* ``fused online``: the online iSAM2 pass of the offline run (its ``metrics_online``: the
  same as mode online; its per-frame estimates are the ``online_*`` columns of frames.csv);
* ``fused offline``: mode offline (batch smoothing after the online pass).

Errors are those of ``frames.csv``: the IMU pose in the truth's axes (lateral, longitudinal
m; yaw deg); positions are (east, north) m of the drive's local frame (``summary.json``
``local_frame``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.report import print_table
from sibcl_fg.eval.run_tracks import (
    METHODS,
    Track,
    demo_tracks,
    plot_runs,
    plot_tracks_cdfs,
    plot_tracks_drift,
    plot_tracks_map,
    redraw_frame_figures,
    run_tracks,
    satellite_mosaic,
    track_of,
    truth_of,
)
from sibcl_fg.io import csv_text

log = logging.getLogger(__name__)

DEMO_KIND = "sibcl-fg demo"
"""``summary.json["kind"]`` of a demo folder."""
DEMO_MODES: tuple[str, ...] = ("odometry", "single", "offline")
"""The smooth modes the demo runs; each in the subfolder of its name."""
TIMING_STAGES: tuple[str, ...] = (
    "load", "odometry", "sample", "gafe", "lm", "fusion", "batch", "total",
)  # fmt: skip
"""Stages of ``summary.json["timing_ms_per_frame"]`` (``<stage>_ms``)."""
TABLE_KEYS: tuple[str, ...] = (
    "method",
    "lateral_median_m", "lateral_p95_m",
    "longitudinal_median_m", "longitudinal_p95_m",
    "yaw_median_deg", "yaw_p95_deg",
    "ate_rmse_m", "drift_m_per_100m",
    "fixes_used", "fixes_rejected",
    *(f"{s}_ms" for s in TIMING_STAGES),
)  # fmt: skip
"""Keys of a table row (``table.csv`` header, ``summary.json["table"]["rows"]``)."""
TABLE_LABELS: tuple[str, ...] = (
    "method",
    "lat med m", "lat p95 m", "lon med m", "lon p95 m", "yaw med deg", "yaw p95 deg",
    "ATE m", "drift m/100m", "fixes used", "fixes rejected",
    "load ms", "odom ms", "sample ms", "GaFE ms", "LM ms", "fusion ms", "batch ms", "total ms",
)  # fmt: skip
"""Display labels of :data:`TABLE_KEYS` (times: ms per frame)."""


# --------------------------------------------------------------------------- loading
@dataclass
class Run:
    """One saved smooth run."""

    path: Path
    summary: dict[str, Any]
    frames: dict[str, np.ndarray]  # frames.csv columns (eval.frames_csv.read_frames_csv)
    config: dict[str, Any]  # config.yaml ({} when missing)

    @property
    def mode(self) -> str:
        return str(self.summary.get("mode", ""))


def read_run_summary(run_dir: str | Path) -> dict[str, Any]:
    """``summary.json`` of a finished smooth output folder; ``DataError`` naming the folder for
    one holding :data:`~sibcl_fg.io.INCOMPLETE` or no ``summary.json`` (the last file a run
    writes: the run did not finish), or an unreadable one."""
    from sibcl_fg.io import refuse_incomplete

    d = Path(run_dir)
    refuse_incomplete(d)
    path = d / "summary.json"
    if not path.is_file() and (d / "frames.csv").is_file():
        raise DataError(f"{d}: no summary.json: the run did not finish (killed or failed?); "
                        "run it again")  # fmt: skip
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"{d}: not a smooth output folder (summary.json: {err})") from err
    if not isinstance(summary, dict):
        raise DataError(f"{path}: not a smooth summary (a JSON object expected)")
    return summary


def check_frames_count(run_dir: str | Path, summary: Mapping[str, Any], n_rows: int) -> None:
    """Refuse a ``frames.csv`` of ``n_rows`` rows when the run's summary counts other frames
    (a table cut at a line boundary, or the files of two runs)."""
    n_frames = summary.get("n_frames")
    if isinstance(n_frames, int) and n_rows != n_frames:
        raise DataError(f"{Path(run_dir) / 'frames.csv'}: {n_rows} frames, but summary.json has "
                        f"n_frames {n_frames}: the table is incomplete")  # fmt: skip


def load_run(run_dir: str | Path) -> Run:
    """``summary.json``, ``frames.csv`` and ``config.yaml`` of a finished smooth output folder
    (:func:`read_run_summary`, :func:`check_frames_count`)."""
    import yaml

    from sibcl_fg.eval.frames_csv import read_frames_csv

    d = Path(run_dir)
    summary = read_run_summary(d)
    frames = read_frames_csv(d / "frames.csv")
    check_frames_count(d, summary, len(frames["frame"]))
    config: dict[str, Any] = {}
    if (d / "config.yaml").is_file():
        try:
            config = yaml.safe_load((d / "config.yaml").read_text(encoding="utf-8")) or {}
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            problem = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise DataError(f"{d / 'config.yaml'}: not a readable config ({problem})") from None
        if not isinstance(config, dict):
            raise DataError(f"{d / 'config.yaml'}: not a config (a mapping expected)")
    return Run(d, summary, frames, config)


def is_demo_folder(path: str | Path) -> bool:
    """True for a folder written by ``sibcl-fg demo`` (its summary.json says so)."""
    p = Path(path) / "summary.json"
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("kind") == DEMO_KIND
    except (OSError, ValueError, AttributeError):
        return False


def load_demo_runs(demo_dir: str | Path) -> dict[str, Run]:
    """The runs of a demo folder (:data:`DEMO_MODES`), by mode; ``DataError`` naming the run
    folder when one is missing (a report without it would silently drop its rows)."""
    d = Path(demo_dir)
    for m in DEMO_MODES:
        if not (d / m).is_dir():
            raise DataError(f"{d / m}: the {m} run of the demo folder {d} is missing; run the "
                            "demo again")  # fmt: skip
    return {m: load_run(d / m) for m in DEMO_MODES}


# --------------------------------------------------------------------------- the table
def _stat(metrics: Mapping[str, Any] | None, axis: str, key: str) -> float | None:
    if not metrics or not isinstance(metrics.get(axis), Mapping):
        return None
    v = metrics[axis].get(key)
    return None if v is None else float(v)


def method_row(
    method: str,
    metrics: Mapping[str, Any] | None,
    summary: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One table row (:data:`TABLE_KEYS`) from ``trajectory_metrics`` output; fix counts and
    times per stage from the run's ``summary`` when given (None otherwise)."""
    m = metrics or {}
    row: dict[str, Any] = {"method": method}
    for axis, unit in (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg")):
        row[f"{axis}_median_{unit}"] = _stat(m, f"{axis}_{unit}", "median")
        row[f"{axis}_p95_{unit}"] = _stat(m, f"{axis}_{unit}", "p95")
    row["ate_rmse_m"] = m.get("ate_rmse_m")
    row["drift_m_per_100m"] = m.get("drift_m_per_100m")
    fixes = (summary or {}).get("fixes") or {}
    row["fixes_used"] = fixes.get("used")
    row["fixes_rejected"] = fixes.get("rejected")
    timing = (summary or {}).get("timing_ms_per_frame") or {}
    for s in TIMING_STAGES:
        v = timing.get(f"{s}_ms")
        row[f"{s}_ms"] = None if v is None else float(v)
    return row


def demo_rows(runs: Mapping[str, Run]) -> list[dict[str, Any]]:
    """The demo's rows: noisy prior, KISS-ICP only, single-frame SIBCL, fused online, fused
    offline (those whose run exists)."""
    rows = []
    if "single" in runs:
        rows.append(method_row(METHODS["prior"], runs["single"].summary.get("metrics_prior")))
    if "odometry" in runs:
        s = runs["odometry"].summary
        rows.append(method_row(METHODS["odometry"], s.get("metrics"), {
            "timing_ms_per_frame": s.get("timing_ms_per_frame")}))  # fmt: skip
    if "single" in runs:
        s = runs["single"].summary
        rows.append(method_row(METHODS["single"], s.get("metrics"), s))
    if "offline" in runs:
        s = runs["offline"].summary
        if s.get("metrics_online") is not None:
            rows.append(method_row(METHODS["online"], s["metrics_online"], s))
        rows.append(method_row(METHODS["offline"], s.get("metrics"), s))
    return rows


def run_rows(run: Run) -> list[dict[str, Any]]:
    """The rows of one smooth run: its prior (mode single) or its fixes (online / offline),
    the online pass (offline) and the run itself."""
    s, mode = run.summary, run.mode
    rows = []
    if mode == "single":
        rows.append(method_row(METHODS["prior"], s.get("metrics_prior")))
    elif mode in ("online", "offline"):
        rows.append(method_row(METHODS["fixes"], s.get("metrics_fixes")))
    if mode == "offline" and s.get("metrics_online") is not None:
        rows.append(method_row(METHODS["online"], s["metrics_online"], s))
    if mode == "odometry":
        rows.append(method_row(METHODS["odometry"], s.get("metrics"), {
            "timing_ms_per_frame": s.get("timing_ms_per_frame")}))  # fmt: skip
    else:
        rows.append(method_row(METHODS.get(mode, mode), s.get("metrics"), s))
    return rows


def demo_caption(runs: Mapping[str, Run], demo: bool = True) -> str:
    """What the table shows (frames, length and, for the demo, where each row comes from)."""
    any_run = next(iter(runs.values()), None)
    s = any_run.summary if any_run is not None else {}
    m = s.get("metrics") or {}
    n, length = s.get("n_frames"), m.get("length_m")
    where = f"{s.get('drive', '?')}: {n} frames, {length or 0.0:.0f} m. " if any_run else ""
    text = (
        f"{where}Errors of the IMU pose in the truth's axes (median and 95th percentile of "
        "|error|), ATE = position RMSE, drift = slope of the position error against the "
        "distance travelled (m per 100 m), times in ms per frame by stage."
    )
    if demo:
        text += (
            " Noisy prior: the paper's prior sampled per frame (+-10 m, +-30 deg) of the "
            "single-frame run. Fused online: the online iSAM2 pass of the offline run "
            "(metrics_online, identical to mode online); its fixes and times are those of the "
            "offline run (the batch smoothing is timed apart, as batch)."
        )
    return text


def table_i(run: Run) -> dict[str, Any]:
    """The paper's Table I metrics (``sibcl_fg.eval.metrics.metrics_dict``: medians, recalls
    at 0.25/0.5/1/2 m and 1/2/4 deg) of a run's frames.csv errors; ``initial`` holds the
    prior's, ``n_failed`` counts the frames without a used fix."""
    from sibcl_fg.eval.metrics import metrics_dict

    c = run.frames
    n = len(c["frame"])
    timing = run.summary.get("timing_ms_per_frame") or {}

    def per_frame(key: str) -> np.ndarray | None:
        v = timing.get(key)
        return None if v is None else np.full(n, float(v))

    return metrics_dict(
        c["err_lateral_m"],
        c["err_longitudinal_m"],
        c["err_yaw_deg"],
        failed=np.asarray(c["fix_status"]) != "used",
        gafe_ms=per_frame("gafe_ms"),
        lm_ms=per_frame("lm_ms"),
        init_lateral=c["prior_err_lateral_m"],
        init_longitudinal=c["prior_err_longitudinal_m"],
        init_yaw_deg=c["prior_err_yaw_deg"],
    )


def table_i_rows(metrics: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Columns and rows (noisy prior, single-frame SIBCL) of the Table I section."""
    from sibcl_fg.eval.metrics import table_cells, table_header

    columns = [c.strip() for c in table_header().splitlines()[0].strip().strip("|").split("|")]
    rows = []
    if metrics.get("initial"):
        rows.append([METHODS["prior"], *table_cells(metrics["initial"])])
    rows.append([METHODS["single"], *table_cells(metrics)])
    return columns, rows


def table_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """``table.csv`` text (:func:`sibcl_fg.io.csv_text`): header :data:`TABLE_KEYS`, empty
    cells for missing or non-finite values."""

    def cell(v: Any) -> Any:
        return None if isinstance(v, float) and not math.isfinite(v) else v

    return csv_text(TABLE_KEYS, ([cell(r.get(k)) for k in TABLE_KEYS] for r in rows))


def table_cells_of(rows: Sequence[Mapping[str, Any]]) -> list[list[Any]]:
    """Rows as lists in :data:`TABLE_KEYS` order (for the report)."""
    return [[r.get(k) for k in TABLE_KEYS] for r in rows]


def print_rows(
    rows: Sequence[Mapping[str, Any]],
    title: str = "sibcl-fg demo",
    caption: str = "",
    console: Any = None,
) -> Any:
    """Print the rows as one rich table (returns it; :func:`sibcl_fg.eval.report.print_table`)."""
    return print_table(title, TABLE_LABELS, table_cells_of(rows), caption, console=console,
                       min_width=200)  # fmt: skip


# --------------------------------------------------------------------------- report
_PLOT_HEADINGS = {
    "trajectories.png": "Trajectories on the satellite mosaic",
    "drift.png": "Drift: error versus distance travelled",
    "error_cdfs.png": "Error distributions",
}
_PLOT_TEXT = {
    "trajectories.png": "Trajectories over the satellite mosaic (local metres): truth (black), "
    "the per-frame noisy priors and single-frame SIBCL estimates (dots), KISS-ICP dead "
    "reckoning and the fused trajectory with its 2-sigma position ellipses.",
    "drift.png": "Drift analysis: position error against the distance travelled.",
    "error_cdfs.png": "Cumulative distributions of |lateral|, |longitudinal| and |yaw| errors "
    "(dotted: the Table I thresholds).",
}


def write_run_report(
    run_dir: str | Path,
    title: str,
    rows: Sequence[Mapping[str, Any]],
    caption: str,
    plots: Sequence[Path],
    frame_plots: Sequence[Path],
    table_i_metrics: Mapping[str, Any] | None = None,
    notes: str = "",
) -> Path:
    """``run_dir/report.html``: the table, Table I, the plots and the per-frame figures."""
    from sibcl_fg.eval.report import write_report

    run_dir = Path(run_dir)
    sections: list[dict[str, Any]] = [{
        "heading": "Summary",
        "text": (notes + "\n\n" + caption).strip(),
        "table": {"columns": list(TABLE_LABELS), "rows": table_cells_of(rows)},
    }]  # fmt: skip
    if table_i_metrics is not None:
        cols, trows = table_i_rows(table_i_metrics)
        sections.append({
            "heading": "Single-frame evaluation (paper Table I)",
            "text": "Medians and recalls (% of frames within 0.25 / 0.5 / 1 / 2 m and "
            "1 / 2 / 4 deg) of the single-frame run's errors (IMU pose, truth's axes), and of "
            "its sampled priors.",
            "table": {"columns": cols, "rows": trows},
        })  # fmt: skip
    for p in plots:
        heading = _PLOT_HEADINGS.get(p.name, p.stem.replace("_", " ").capitalize())
        sections.append({"heading": heading, "text": _PLOT_TEXT.get(p.name, ""), "images": [p]})
    if frame_plots:
        sections.append({
            "heading": "Frames",
            "text": "Per frame: LiDAR points on the satellite crop at the initial (red), true "
            "(green) and estimated (blue) poses with the LM iterates (yellow; paper Fig. 4/5), "
            "and the GaFE attention maps of both views (paper Fig. 3). Crop around the GPS "
            "position, prior as in the single-frame run.",
            "images": list(frame_plots),
        })  # fmt: skip
    cfg = run_dir / "config.yaml"
    if cfg.is_file():
        sections.append({"heading": "Configuration", "text": cfg.read_text()})
    return write_report(run_dir / "report.html", title, sections)


def redraw(run_dir: str | Path, dpi: float = 110) -> dict[str, Any]:
    """Redraw the plots and the report of a demo folder or of one smooth folder from its
    files. Returns ``{"kind", "title", "caption", "rows", "table_i", "plots", "frame_plots",
    "report"}`` (``table_i``: the Table I metrics of the single-frame run, or None)."""
    d = Path(run_dir)
    plots_dir = d / "plots"
    if is_demo_folder(d):
        summary = json.loads((d / "summary.json").read_text())
        runs = load_demo_runs(d)
        truth_run = runs.get("offline") or runs.get("single") or next(iter(runs.values()))
        rows = summary.get("table", {}).get("rows") or demo_rows(runs)
        caption = summary.get("caption") or demo_caption(runs)
        tim = summary.get("table_i") or (table_i(runs["single"]) if "single" in runs else None)
        title = f"sibcl-fg demo: {truth_run.summary.get('drive', d.name)}"
        plots = plot_runs(truth_run, demo_tracks(runs), plots_dir, title, dpi)
        notes = summary.get("notes", "")
        kind = "demo"
    elif (d / "frames.csv").is_file():
        run = load_run(d)
        rows = run_rows(run)
        caption = demo_caption({run.mode: run}, demo=False)
        tim = table_i(run) if run.mode == "single" else None
        title = f"sibcl-fg smooth ({run.mode}): {run.summary.get('drive', d.name)}"
        plots = plot_runs(run, run_tracks(run), plots_dir, title, dpi)
        notes, kind = "", "smooth"
    else:
        raise DataError(f"{d}: neither a demo folder (summary.json of kind {DEMO_KIND!r}) nor a "
                        "smooth output folder (frames.csv)")  # fmt: skip
    frame_plots = redraw_frame_figures(plots_dir, dpi)
    report = write_run_report(d, title, rows, caption, plots, frame_plots, tim, notes)
    return {"kind": kind, "title": title, "caption": caption, "rows": rows, "table_i": tim,
            "plots": plots, "frame_plots": frame_plots, "report": report}  # fmt: skip


__all__ = [
    "DEMO_KIND",
    "DEMO_MODES",
    "METHODS",
    "TABLE_KEYS",
    "TABLE_LABELS",
    "TIMING_STAGES",
    "Run",
    "Track",
    "check_frames_count",
    "demo_caption",
    "demo_rows",
    "demo_tracks",
    "is_demo_folder",
    "load_demo_runs",
    "load_run",
    "method_row",
    "plot_runs",
    "plot_tracks_cdfs",
    "plot_tracks_drift",
    "plot_tracks_map",
    "print_rows",
    "read_run_summary",
    "redraw",
    "redraw_frame_figures",
    "run_rows",
    "run_tracks",
    "satellite_mosaic",
    "table_csv",
    "table_i",
    "table_i_rows",
    "track_of",
    "truth_of",
    "write_run_report",
]
