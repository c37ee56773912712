"""``sibcl-fg evaluate``: the paper's single-frame evaluation of a trained model on a split.

For every frame of the split the model refines the initial pose; the errors of the initial and
of the final pose are the components of the CAMERA position error along the true camera's
right (lateral) and forward (longitudinal) axes on the ground, and the wrapped yaw difference in
degrees (REFERENCE.md, Table I). Outputs in ``out_dir``:

* ``metrics.json``: :func:`sibcl_fg.eval.metrics.metrics_dict` of the final errors (the required
  keys ``n_frames``, ``n_failed``, ``lateral``, ``longitudinal``, ``yaw``, ``runtime_ms``;
  extras ``p90``, ``mean``, ``max``, ``initial``, ``improvement_p90``, ``meta``).
* ``per_frame.csv``: one row per split frame in split order, columns
  :data:`sibcl_fg.eval.per_frame.CSV_COLUMNS`.
* ``config.yaml``: the resolved :class:`EvalConfig` and the model config used.

``metrics.json`` is written last, and the folder holds ``INCOMPLETE`` until all three are there.

Priors: split lines that carry offsets use them (``use_split_offsets``); lines without get an
initial pose drawn per frame from ``sample.init`` (``--init-seed``, the box
``--init-lateral/--init-longitudinal/--init-yaw``, by default the paper's +-10 m, +-10 m,
+-30 deg), a pure function of the seed and the frame key.

Scale-out: under ``torchrun`` (``WORLD_SIZE > 1``) every rank takes the frames
``rank::world_size``, and rank 0 gathers the per-frame records and writes the files, so the
metrics equal those of a single process.

This module is only the command: it resolves the config, then calls the checkpoint
(:mod:`sibcl_fg.checkpoint`), the process set-up (:mod:`sibcl_fg.runtime`) and the evaluation
loop (:mod:`sibcl_fg.eval.single_frame`), and prints and writes the results.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from sibcl_fg.checkpoint import (
    load_checkpoint,
    load_model,
    model_config_of,
    resolve_checkpoint,
)
from sibcl_fg.config import (
    ConfigError,
    check_range,
    deep_merge,
    from_dict,
    parse_overrides,
    save_config,
    to_dict,
)
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.errors import OutputError
from sibcl_fg.eval.metrics import print_table, table_header, table_row
from sibcl_fg.eval.per_frame import per_frame_csv
from sibcl_fg.eval.single_frame import metrics_of_records, run_frames
from sibcl_fg.io import atomic_write_text, mark_complete, mark_incomplete
from sibcl_fg.runtime import check_device, resolve_device, setup_distributed

# --------------------------------------------------------------------------- config
MAX_BATCH_SIZE = 4096
MAX_WORKERS = 256
"""Upper bounds of ``batch_size`` and ``num_workers``: beyond them memory or processes run out."""


@dataclass
class EvalConfig:
    """What ``sibcl-fg evaluate`` runs (resolved: defaults, the checkpoint's training inputs,
    the command's options, then ``key=value`` overrides)."""

    checkpoint: str = ""  # the model file (resolved path)
    dataset: str = "kitti"  # a name in sibcl_fg.data.registry.DATASETS
    root: Path = Path("data/KITTI")  # the dataset root (--data)
    split: str = "test1"  # a split file path or name (--split)
    layout: str | None = None  # KITTI-CVL satellite layout; None: the training layout
    sample: SampleConfig = field(default_factory=SampleConfig)  # sizes: from training
    use_split_offsets: bool = True  # priors from a split line's three numbers when present
    options: dict[str, Any] = field(default_factory=dict)  # further dataset config keys
    model: dict[str, Any] = field(default_factory=dict)  # overrides of the checkpoint's model
    batch_size: int = 1
    num_workers: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    max_frames: int | None = None  # the first N frames of the split only

    def __post_init__(self) -> None:
        check_range("batch_size", self.batch_size, ge=1, le=MAX_BATCH_SIZE)
        check_range("num_workers", self.num_workers, ge=0, le=MAX_WORKERS)
        check_range("max_frames", self.max_frames, ge=1, none_ok=True)
        check_device(self.device)


def _dataset_dict(cfg: EvalConfig) -> dict[str, Any]:
    d: dict[str, Any] = {"root": cfg.root, "split": cfg.split, "sample": cfg.sample}
    if cfg.dataset == "kitti":
        d["use_split_offsets"] = cfg.use_split_offsets
        d["layout"] = cfg.layout or "patches"
        if cfg.max_frames is not None:
            d["max_frames"] = cfg.max_frames
    elif cfg.layout is not None:
        d["layout"] = cfg.layout
    return deep_merge(d, dict(cfg.options))


def resolve_eval_config(
    data_root: str | Path,
    split_file: str | Path,
    checkpoint_path: Path,
    ckpt: dict[str, Any],
    init_seed: int = 0,
    init_lateral_m: float | None = None,
    init_longitudinal_m: float | None = None,
    init_yaw_deg: float | None = None,
    overrides: Sequence[str] = (),
) -> EvalConfig:
    """Defaults <- the checkpoint's training dataset, layout and sample sizes (not its prior
    box: evaluation priors default to the paper's +-10 m / +-30 deg) <- the arguments <-
    ``key=value`` overrides."""
    tc = ckpt.get("train_config") or {}
    data = tc.get("data") or {}
    base: dict[str, Any] = {}
    if isinstance(data.get("dataset"), str):
        base["dataset"] = data["dataset"]
    if data.get("layout") is not None:
        base["layout"] = data["layout"]
    sample = dict(data.get("sample") or {})
    sample.pop("init", None)
    sample.pop("crop_jitter_m", None)  # the paper's protocol: the crop at the GPS point
    init: dict[str, Any] = {"seed": int(init_seed)}
    if init_lateral_m is not None:
        init["lateral_m"] = float(init_lateral_m)
    if init_longitudinal_m is not None:
        init["longitudinal_m"] = float(init_longitudinal_m)
    if init_yaw_deg is not None:
        init["yaw_deg"] = float(init_yaw_deg)
    sample["init"] = init
    base.update(
        {"checkpoint": str(checkpoint_path), "root": str(data_root), "split": str(split_file),
         "sample": sample}
    )  # fmt: skip
    merged = deep_merge(base, parse_overrides(list(overrides)))
    try:
        return from_dict(EvalConfig, merged)
    except TypeError as err:
        raise ConfigError(f"evaluate config: {err}") from err


# --------------------------------------------------------------------------- evaluate
def evaluate(
    data_root: str | Path,
    split_file: str | Path,
    checkpoint: str | Path | None = None,
    init_seed: int = 0,
    out_dir: str | Path = "outputs/eval",
    *,
    overrides: Sequence[str] = (),
    init_lateral_m: float | None = None,
    init_longitudinal_m: float | None = None,
    init_yaw_deg: float | None = None,
    model_factory: Callable[[Any], torch.nn.Module] | None = None,
    name: str = "SIBCL (ours)",
    progress: bool = True,
    print_results: bool = True,
) -> dict[str, Any]:
    """Evaluate a checkpoint on a split and write ``metrics.json``, ``per_frame.csv`` and
    ``config.yaml`` into ``out_dir`` (see the module docstring). Returns the metrics dict (on
    every rank under torchrun; only rank 0 writes).

    ``checkpoint``: a file written by ``sibcl-fg train`` (default: the bundled
    ``sibcl_fg/assets/sibcl_default.pt``). ``overrides``: ``key=value`` items of
    :class:`EvalConfig` (``batch_size=4``, ``sample.n_points=2000``, ``layout=tiles``,
    ``model.solver.iterations=10``). ``model_factory`` builds the model from its config
    (default ``SIBCLModel``; tests pass a stand-in).
    """
    from sibcl_fg.data.registry import make_dataset

    ckpt_path = resolve_checkpoint(checkpoint)
    ckpt = load_checkpoint(ckpt_path, map_location="cpu")
    cfg = resolve_eval_config(data_root, split_file, ckpt_path, ckpt, init_seed, init_lateral_m,
                              init_longitudinal_m, init_yaw_deg, overrides)  # fmt: skip
    ctx = setup_distributed(cfg.device)
    try:
        model, model_cfg = load_model(ckpt, cfg.model, device=ctx.device, factory=model_factory,
                                      source=ckpt_path, log_differences=ctx.is_main)  # fmt: skip
        dataset = make_dataset(cfg.dataset, _dataset_dict(cfg))
        n = len(dataset) if cfg.max_frames is None else min(len(dataset), cfg.max_frames)
        indices = list(range(n))[ctx.rank :: ctx.world_size]
        t0 = time.perf_counter()
        records = run_frames(model, dataset, indices, ctx.device, cfg.batch_size,
                             cfg.num_workers, progress=progress and ctx.is_main)  # fmt: skip
        wall = time.perf_counter() - t0
        merged = [r for part in ctx.gather(records) for r in part]
        merged.sort(key=lambda r: r["index"])
        metrics = metrics_of_records(merged)
        metrics["meta"] = {
            "checkpoint": str(ckpt_path),
            "checkpoint_step": ckpt.get("step"),
            "dataset": cfg.dataset,
            "root": str(cfg.root),
            "split": str(getattr(dataset, "split_file", cfg.split)),
            "init": to_dict(cfg.sample.init),
            "world_size": ctx.world_size,
            "device": str(ctx.device),
            "wall_s_rank0": wall,
        }
        if ctx.is_main:
            _write_results(Path(out_dir), metrics, merged, cfg, model_cfg)
            if print_results:
                print(table_header())
                print(table_row(metrics, name))
                print_table({name: metrics}, title=f"Table I - {Path(cfg.split).name}")
        ctx.barrier()
        return metrics
    finally:
        ctx.close()


def _write_results(
    out: Path,
    metrics: dict[str, Any],
    records: Sequence[dict[str, Any]],
    cfg: EvalConfig,
    model_cfg: Any,
) -> None:
    """``per_frame.csv``, ``config.yaml``, then ``metrics.json`` (the file readers take for a
    finished evaluation) into ``out``. The folder holds ``INCOMPLETE`` until all three are
    written and an earlier run's ``metrics.json`` goes first, so that a failed write (a full
    disk) leaves a folder that is visibly not complete; the error is one ``OutputError``
    naming the file."""
    try:
        mark_incomplete(out, "sibcl-fg evaluate")
        (out / "metrics.json").unlink(missing_ok=True)
        atomic_write_text(out / "per_frame.csv", per_frame_csv(records))
        save_config({"eval": to_dict(cfg), "model": to_dict(model_cfg)}, out)
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
        mark_complete(out)
    except OSError as err:
        where = err.filename or out
        what = os.strerror(err.errno) if err.errno else str(err)
        raise OutputError(f"{where}: {what}; {out} is not a complete evaluation") from err


# pipeline.py (being replaced by sibcl_fg.sequential) still imports _model_config,
# resolve_checkpoint and resolve_device from here; their homes are sibcl_fg.checkpoint and
# sibcl_fg.runtime.
_model_config = model_config_of

__all__ = ["EvalConfig", "evaluate", "resolve_checkpoint", "resolve_device", "resolve_eval_config"]
