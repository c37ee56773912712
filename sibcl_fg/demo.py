"""The main job (``sibcl-fg demo``): sequential localization of a synthetic drive in a town no
model was trained on, compared method by method, with plots and a self-contained report.

Steps (:func:`run_demo`):

1. data: the drive of :attr:`DemoConfig.data` (default ``data/demo/suburb_301``: style
   suburb, seed 301, one drive, 400 m; the bundled model was trained on seeds 101-106 and
   evaluated on 201-203). A world whose ``world.json`` matches the config (and has enough
   frames) is reused, anything else is generated (into a temporary folder, then renamed into
   place); a folder is only replaced when it is empty or the demo created it (it holds
   :data:`DEMO_MARKER`), any other one is refused saying what differs. With
   :attr:`DemoConfig.drive` set, ``data`` is used as it is, never generated.
2. the model: built once (the bundled checkpoint or ``checkpoint``) and passed to every run;
3. ``smooth`` in the modes ``odometry`` (KISS-ICP only), ``single`` (SIBCL on every frame from
   the paper's sampled +-10 m / +-30 deg priors: the single-frame evaluation on the drive) and
   ``offline`` (whose online iSAM2 pass, ``metrics_online``, is the online row);
4. the table (:mod:`sibcl_fg.eval.runs`): noisy prior, KISS-ICP only, single-frame SIBCL,
   fused online, fused offline; and the paper's Table I of the single-frame run;
5. per-frame figures (paper Fig. 3 and 4/5) of a few frames, the trajectory, drift and error
   CDF plots, ``report.html``.

Outputs: ``<out>/<timestamp>/`` with ``config.yaml`` (this config), ``odometry/``,
``single/``, ``offline/`` (smooth outputs), ``summary.json`` (``"kind": "sibcl-fg demo"``, the
table, Table I, wall times), ``table.csv``, ``plots/*.png`` (and ``plots/frame_*.npz``, the
per-frame figures' data) and ``report.html``; ``<out>/latest`` points at the newest run.
``sibcl-fg plot --run <out>/latest`` redraws the plots and the report from these files.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.config import (
    ConfigError,
    atomic_write_text,
    check_range,
    deep_merge,
    from_dict,
    parse_overrides,
    save_config,
    to_dict,
)

log = logging.getLogger(__name__)

DEMO_DATA_DIR = Path("data/demo")
"""Where demo worlds are generated: ``data/demo/<style>_<seed>`` (``data/`` is not tracked)."""
DEFAULT_DATA = DEMO_DATA_DIR / "suburb_301"
"""The default demo drive's dataset root."""
DEMO_MARKER = ".sibcl-fg-demo-world"
"""File that :func:`generate_world` puts into each world it creates: only such a folder (or
an empty one) is ever replaced by the demo."""
DEMO_MAX_FRAMES = 100_000  # frames of a drive (2.8 h at 10 Hz), as synth --frames
DEMO_MAX_SIZE_M = 2000.0  # m, a generated town core, as synth --size (rasters grow as its square)
DEMO_DPI_RANGE = (10.0, 1000.0)  # plot_dpi; the top is plot --dpi's (cli.PLOT_MAX_DPI)


@dataclass
class DemoConfig:
    """What ``sibcl-fg demo`` runs; every field can be set as ``key=value``."""

    data: Path | None = None  # dataset root of the drive; None: data/demo/<style>_<seed>
    drive: str = ""  # <date>_drive_<NNNN>_sync: use data as it is; "": the generated world's drive
    style: str = "suburb"  # town style of a generated world
    seed: int = 301  # world seed (training towns: 101-106, evaluation towns: 201-203)
    size_m: float = 400.0  # m, side of the generated town core
    frames: int = 300  # frames of the drive to run (10 Hz)
    start: int = 0  # first frame index
    checkpoint: str = ""  # SIBCL model ("" = the bundled default)
    smooth: dict[str, Any] = field(default_factory=dict)  # SmoothConfig keys for every run
    frame_figures: int = 3  # frames with per-frame figures
    plot_dpi: float = 110.0
    device: str = "auto"  # auto | cpu | cuda
    progress: bool = True  # progress bars

    def __post_init__(self) -> None:
        if self.data is None:
            self.data = DEMO_DATA_DIR / f"{self.style}_{self.seed}"
        check_range("frames", self.frames, ge=2, le=DEMO_MAX_FRAMES)  # >= 2: a sequence
        for key in ("start", "frame_figures", "seed"):
            check_range(key, getattr(self, key), ge=0)
        check_range("size_m", self.size_m, gt=0, le=DEMO_MAX_SIZE_M)
        check_range("plot_dpi", self.plot_dpi, ge=DEMO_DPI_RANGE[0], le=DEMO_DPI_RANGE[1])
        if not self.drive:  # the drive to generate has start + frames frames
            check_range("start + frames", self.start + self.frames, le=DEMO_MAX_FRAMES)
        for key in ("mode", "root", "drive"):
            if key in self.smooth:
                raise ConfigError(f"smooth.{key}: set by the demo (use data / drive instead)")
        from sibcl_fg.sequential import SmoothConfig

        from_dict(SmoothConfig, self.smooth, prefix="smooth")  # its range checks, before any work


def load_demo_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), **fields: Any
) -> DemoConfig:
    """Defaults <- YAML ``path`` <- ``fields`` (the command's options) <- ``key=value``."""
    from sibcl_fg.config import load_yaml

    data: dict[str, Any] = load_yaml(path) if path is not None else {}
    data = deep_merge(data, {k: v for k, v in fields.items() if v is not None})
    data = deep_merge(data, parse_overrides(list(overrides)))
    try:
        return from_dict(DemoConfig, data)
    except (ConfigError, TypeError) as err:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}demo config: {err}") from err


# --------------------------------------------------------------------------- data
def _read_world(root: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((root / "world.json").read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def world_differences(root: str | Path, cfg: DemoConfig) -> list[str]:
    """How ``root/world.json`` differs from the world the config asks for (this generator's
    version, style, seed, one drive, size, no test town or margin, at least ``start + frames``
    frames), one ``"<what> <found> (wanted <wanted>)"`` item each; empty when it matches."""
    from sibcl_fg.synth.export import EXPORT_VERSION
    from sibcl_fg.synth.world import GENERATOR_VERSION

    doc = _read_world(Path(root))
    if doc is None:
        return ["no readable world.json"]
    cmd = (doc.get("config") or {}).get("command")
    if not isinstance(cmd, dict):
        return ["world.json has no config.command"]

    def num(value: Any, kind: type) -> Any:
        try:
            return kind(value)
        except (TypeError, ValueError):
            return value

    need = cfg.start + cfg.frames
    found_frames = num(cmd.get("frames"), int)
    checks = [
        ("generator_version", doc.get("generator_version"), GENERATOR_VERSION, None),
        ("export_version", doc.get("export_version"), EXPORT_VERSION, None),
        ("style", cmd.get("style"), cfg.style, None),
        ("seed", num(cmd.get("seed"), int), int(cfg.seed), None),
        ("drives", num(cmd.get("drives"), int), 1, None),
        ("size_m", num(cmd.get("size_m"), float), float(cfg.size_m), None),
        ("test_style", cmd.get("test_style"), None, None),
        ("margin_m", cmd.get("margin_m"), None, None),
        ("frames", found_frames, need,
         isinstance(found_frames, int) and found_frames >= need),
    ]  # fmt: skip
    out = []
    for what, found, wanted, ok in checks:
        if ok is None:
            ok = found == wanted
        if not ok:
            want = f">= {wanted}" if what == "frames" else repr(wanted)
            out.append(f"{what} {found!r} (wanted {want})")
    return out


def world_matches(root: str | Path, cfg: DemoConfig) -> bool:
    """True when ``root/world.json`` is a world of this generator made with the config's
    style, seed, one drive and size, with at least ``start + frames`` frames."""
    return not world_differences(root, cfg)


def _world_drive(doc: dict[str, Any]) -> str:
    main = next(t for t in doc["towns"] if t.get("role") == "main")
    return str(main["drives"][-1]["folder"])


def _drive_dir(root: Path, drive: str) -> Path:
    date = drive.split("_drive_")[0]
    raw = root / "raw_data" if (root / "raw_data").is_dir() else root
    return raw / date / drive


def _made_by_demo(folder: Path) -> bool:
    """True when ``folder`` was created by :func:`generate_world` (it holds the marker)."""
    return (folder / DEMO_MARKER).is_file()


def _check_replaceable(folder: Path) -> None:
    """Raise ``DataError`` unless ``folder`` is missing, empty or created by the demo."""
    from sibcl_fg.data.oxts import DataError

    if not folder.exists() and not folder.is_symlink():
        return
    if folder.is_dir() and not folder.is_symlink():
        if _made_by_demo(folder) or not any(folder.iterdir()):
            return
    raise DataError(
        f"{folder}: exists and was not created by the demo (no {DEMO_MARKER} in it); "
        "it is left as it is: remove it yourself or choose another --data"
    )


def _remove_demo_folder(folder: Path) -> None:
    """Remove ``folder`` when it is empty or was created by the demo; refuse anything else."""
    _check_replaceable(folder)
    if folder.is_dir():
        shutil.rmtree(folder)


def generate_world(cfg: DemoConfig, root: Path) -> dict[str, Any]:
    """Generate the demo world into ``.<root>.tmp`` and rename it to ``root``; returns its
    ``world.json``. Only an empty ``root`` or one this function created (it holds
    :data:`DEMO_MARKER`) is replaced; anything else raises ``DataError`` before any work."""
    from tqdm import tqdm

    from sibcl_fg.synth.export import synthesize

    root = Path(root)
    tmp = root.with_name(f".{root.name}.tmp")
    _check_replaceable(root)  # before any work
    _remove_demo_folder(tmp)  # a stale one of a killed generation
    tmp.mkdir(parents=True)
    (tmp / DEMO_MARKER).write_text("created by sibcl-fg demo; it may replace this folder\n")
    n = cfg.start + cfg.frames
    log.info("generating the demo world (%s, seed %d, %d frames, %.0f m) in %s",
             cfg.style, cfg.seed, n, cfg.size_m, root)  # fmt: skip
    bar = tqdm(total=n, unit="frame", desc="synth", disable=None if cfg.progress else True)

    def on_total(total: int) -> None:
        bar.total = total
        bar.refresh()

    try:
        doc = synthesize(tmp, style=cfg.style, seed=cfg.seed, n_drives=1, frames=n,
                         size_m=cfg.size_m, progress=bar.update, on_total=on_total)  # fmt: skip
    finally:
        bar.close()
    _remove_demo_folder(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, root)
    return doc


def prepare_data(cfg: DemoConfig) -> tuple[Path, str, dict[str, Any]]:
    """``(root, drive, info)`` of the demo drive, generated when needed (module docstring).
    ``info``: ``{"generated": bool, "generate_s": s, "world": "..."}``.

    A folder is replaced only when the demo created it; any other non-empty folder whose
    ``world.json`` does not match raises ``DataError`` saying what differs."""
    from sibcl_fg.data.oxts import DataError
    from sibcl_fg.io import refuse_incomplete

    root = Path(str(cfg.data))
    if root.is_dir():
        refuse_incomplete(root)
    if cfg.drive:
        if not _drive_dir(root, cfg.drive).is_dir():
            raise DataError(f"{root}: drive {cfg.drive} not found ({_drive_dir(root, cfg.drive)})")
        return root, cfg.drive, {"generated": False, "generate_s": 0.0, "world": "given"}
    diffs = world_differences(root, cfg)
    if not diffs:
        doc = _read_world(root)
        assert doc is not None
        log.info("reusing the demo world %s", root)
        return root, _world_drive(doc), {"generated": False, "generate_s": 0.0, "world": "reused"}
    if root.exists() and not root.is_dir():
        raise DataError(f"{root}: exists and is not a folder; choose another --data")
    if root.is_dir() and any(root.iterdir()) and not _made_by_demo(root):
        if _read_world(root) is None:
            raise DataError(
                f"{root}: exists and is not a synthetic world (no world.json); pass --drive to "
                "run one of its drives as it is, or choose another --data"
            )
        raise DataError(
            f"{root}: holds a synthetic world made with other settings ({'; '.join(diffs)}) "
            "that the demo did not create, so it is not replaced: pass matching settings, "
            "--drive to run one of its drives as it is, or another --data"
        )
    if root.is_dir() and any(root.iterdir()):
        log.info("replacing the demo world %s (%s)", root, "; ".join(diffs))
    t0 = time.perf_counter()
    doc = generate_world(cfg, root)
    info = {"generated": True, "generate_s": time.perf_counter() - t0, "world": "generated"}
    return root, _world_drive(doc), info


# --------------------------------------------------------------------------- model and runs
def smooth_config(
    cfg: DemoConfig, root: Path, drive: str, mode: str, checkpoint: Path | None = None
) -> Any:
    """The SmoothConfig of one demo run (``cfg.smooth`` plus the demo's drive, mode, frames).
    ``root`` is made absolute so that ``sibcl-fg plot`` finds the satellite tiles from any
    working folder."""
    from sibcl_fg.sequential import load_smooth_config

    fixed = {
        "root": str(Path(root).resolve()), "drive": drive, "mode": mode, "start": cfg.start,
        "stop": cfg.start + cfg.frames, "progress": cfg.progress, "device": cfg.device,
        "checkpoint": str(checkpoint) if checkpoint is not None else cfg.checkpoint,
    }  # fmt: skip
    return load_smooth_config(None, [], **deep_merge(dict(cfg.smooth), fixed))


def load_model(cfg: DemoConfig) -> tuple[Any, Path]:
    """The SIBCL model of ``cfg.checkpoint`` (default: the bundled one) with the overrides
    ``cfg.smooth["model"]``, in eval mode on ``cfg.device``; and the checkpoint path."""
    from sibcl_fg.sequential import load_model as load_smooth_model
    from sibcl_fg.sequential import load_smooth_config

    fields = {"checkpoint": cfg.checkpoint, "device": cfg.device,
              "model": dict(cfg.smooth.get("model") or {})}  # fmt: skip
    model, path, _ = load_smooth_model(load_smooth_config(None, [], **fields))
    return model, Path(path)


def pick_frames(names: list[str], k: int) -> list[str]:
    """``k`` frame names spread evenly over the drive (centres of ``k`` equal parts)."""
    if k <= 0 or not names:
        return []
    k = min(k, len(names))  # every frame at most (frame_figures may exceed the frames)
    idx = np.unique(((np.arange(k) + 0.5) * len(names) / k).astype(int))
    return [names[i] for i in idx]


def write_frame_data(
    model: Any, scfg: Any, root: Path, drive: str, names: list[str], run_dir: Path, progress: bool
) -> list[Path]:
    """The per-frame figures' data (``plots/frame_<name>.npz``) of frames ``names`` of the
    drive, samples from the KITTI-CVL dataset of the world (crop around the GPS position,
    prior drawn like the single-frame run's: same key and ``sample.init``)."""
    from tqdm import tqdm

    from sibcl_fg.data.registry import make_dataset
    from sibcl_fg.eval.frame_figures import frame_figure_data, save_frame_data

    if not names:
        return []
    date = drive.split("_drive_")[0]
    split = atomic_write_text(
        run_dir / "frame_figures_split.txt", "".join(f"{date}/{drive}/{n}.png\n" for n in names)
    )
    layout = "patches" if (root / "satmap").is_dir() else "tiles"
    dataset = make_dataset("kitti", {
        "root": str(root), "split": str(split), "layout": layout, "use_split_offsets": False,
        "sample": to_dict(scfg.sample),
    })  # fmt: skip
    out = []
    for i in tqdm(range(len(dataset)), desc="frame figures", unit="frame",
                  disable=None if progress else True):  # fmt: skip
        data = frame_figure_data(model, dataset[i])
        out.append(save_frame_data(data, run_dir / "plots" / f"frame_{names[i]}.npz"))
    return out


def _run_modes(
    cfg: DemoConfig, root: Path, drive: str, model: Any, ckpt_path: Path | None, run_dir: Path,
    wall: dict[str, float],
) -> dict[str, tuple[Any, dict[str, Any]]]:  # fmt: skip
    """``smooth`` in each of :data:`~sibcl_fg.eval.runs.DEMO_MODES` into ``run_dir/<mode>``:
    ``{mode: (its SmoothConfig, its summary)}``; the wall time of each in ``wall``."""
    from sibcl_fg.eval.runs import DEMO_MODES
    from sibcl_fg.sequential import smooth

    done = {}
    for mode in DEMO_MODES:
        t0 = time.perf_counter()
        scfg = smooth_config(cfg, root, drive, mode, ckpt_path)
        summary = smooth(scfg, run_dir / mode, model=None if mode == "odometry" else model,
                         checkpoint_path=ckpt_path)  # fmt: skip
        done[mode] = (scfg, summary)
        wall[f"{mode}_s"] = time.perf_counter() - t0
    return done


def _notes(
    drive: str, root: Path, single: dict[str, Any], ckpt_path: Path | None,
    data_info: dict[str, Any], wall: dict[str, float],
) -> str:  # fmt: skip
    """The report's line on the data, the model and the wall times."""
    from sibcl_fg.eval.runs import DEMO_MODES

    n = int(single["n_frames"])
    length = (single.get("metrics") or {}).get("length_m") or 0.0
    ckpt_text = str(ckpt_path) if ckpt_path is not None else "a model passed in (not a file)"
    data_text = {"generated": f"generated in {data_info['generate_s']:.0f} s",
                 "reused": "reused", "given": "given"}[data_info["world"]]  # fmt: skip
    return (
        f"Drive {drive} of {root} ({data_text}): {n} frames, {length:.0f} m. Model: {ckpt_text}. "
        f"Wall time: data {wall['data_s']:.0f} s, "
        + ", ".join(f"{m} {wall[f'{m}_s']:.0f} s" for m in DEMO_MODES)
        + "."
    )


def _write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")


def _demo_summary(
    run_dir: Path, root: Path, drive: str, data_info: dict[str, Any], ckpt_path: Path | None,
    single: dict[str, Any], names: list[str], wall: dict[str, float],
) -> dict[str, Any]:  # fmt: skip
    """The demo's ``summary.json`` from its saved runs (the table, Table I, wall times)."""
    from sibcl_fg.eval import runs as R

    runs = R.load_demo_runs(run_dir)
    rows = R.demo_rows(runs)
    return {
        "kind": R.DEMO_KIND,
        "drive": drive,
        "root": str(root),
        "data": data_info,
        "n_frames": int(single["n_frames"]),
        "length_m": (single.get("metrics") or {}).get("length_m") or 0.0,
        "checkpoint": str(ckpt_path) if ckpt_path is not None else None,
        "runs": {m: m for m in R.DEMO_MODES},
        "caption": R.demo_caption(runs),
        "notes": _notes(drive, root, single, ckpt_path, data_info, wall),
        "table": {"columns": list(R.TABLE_KEYS), "labels": list(R.TABLE_LABELS), "rows": rows},
        "table_i": R.table_i(runs["single"]),
        "frame_figures": names,
        "wall_s": wall,
    }


def run_demo(
    cfg: DemoConfig, out: str | Path = "outputs/demo", model: Any = None
) -> dict[str, Any]:
    """Run the demo (module docstring) into a new ``out/<timestamp>/``; returns its summary
    (also ``summary.json``) with ``"run_dir"``, ``"report"`` and ``"plots"`` added.

    ``model``: an already built SIBCL model (tests pass a small random one; default: load
    ``cfg.checkpoint`` or the bundled model)."""
    from sibcl_fg.eval import runs as R
    from sibcl_fg.io import timestamped_dir, update_latest

    t_all = time.perf_counter()
    out = Path(out)
    wall: dict[str, float] = {}
    root, drive, data_info = prepare_data(cfg)
    wall["data_s"] = time.perf_counter() - t_all

    t0 = time.perf_counter()
    ckpt_path: Path | None = None
    if model is None:
        model, ckpt_path = load_model(cfg)
    model.eval()
    wall["model_s"] = time.perf_counter() - t0

    run_dir = timestamped_dir(out)  # only now: a run that cannot start leaves no folder
    save_config(cfg, run_dir)
    log.info("demo run folder %s", run_dir)
    done = _run_modes(cfg, root, drive, model, ckpt_path, run_dir, wall)

    t0 = time.perf_counter()
    names = pick_frames([str(n) for n in R.load_run(run_dir / "single").frames["frame"]],
                        cfg.frame_figures)  # fmt: skip
    write_frame_data(model, done["single"][0], root, drive, names, run_dir, cfg.progress)
    wall["frame_figures_s"] = time.perf_counter() - t0

    summary = _demo_summary(run_dir, root, drive, data_info, ckpt_path, done["single"][1], names,
                            wall)  # fmt: skip
    _write_summary(run_dir, summary)
    atomic_write_text(run_dir / "table.csv", R.table_csv(summary["table"]["rows"]))

    t0 = time.perf_counter()
    res = R.redraw(run_dir, dpi=cfg.plot_dpi)
    wall["plots_s"] = time.perf_counter() - t0
    wall["total_s"] = time.perf_counter() - t_all
    plots = [str(p) for p in (*res["plots"], *res["frame_plots"])]
    summary["plots"] = [str(Path(p).relative_to(run_dir)) for p in plots]
    summary["wall_s"] = wall
    _write_summary(run_dir, summary)
    update_latest(out, run_dir)
    log.info("demo done in %.0f s: %s", wall["total_s"], res["report"])
    return {**summary, "run_dir": str(run_dir), "report": str(res["report"]), "title": res["title"]}


__all__ = [
    "DEFAULT_DATA",
    "DEMO_DATA_DIR",
    "DEMO_MARKER",
    "DemoConfig",
    "generate_world",
    "load_demo_config",
    "load_model",
    "pick_frames",
    "prepare_data",
    "run_demo",
    "smooth_config",
    "world_differences",
    "world_matches",
    "write_frame_data",
]
