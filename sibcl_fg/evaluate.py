"""``sibcl-fg evaluate``: the paper's single-frame evaluation of a trained model on a split.

For every frame of the split the model refines the initial pose; the errors of the initial and
of the final pose are the components of the CAMERA position error along the true camera's
right (lateral) and forward (longitudinal) axes on the ground, and the wrapped yaw difference in
degrees (REFERENCE.md, Table I). Outputs in ``out_dir``:

* ``metrics.json``: :func:`sibcl_fg.eval.metrics.metrics_dict` of the final errors (the issue's
  keys ``n_frames``, ``n_failed``, ``lateral``, ``longitudinal``, ``yaw``, ``runtime_ms``; extras
  ``p90``, ``mean``, ``max``, ``initial``, ``improvement_p90``, ``meta``).
* ``per_frame.csv``: one row per split frame in split order, columns :data:`CSV_COLUMNS`
  (signed errors; the covariance of the estimate in (east m, north m, yaw rad); the estimated
  IMU lat / lon / heading converted back to WGS84 with the sample's georeference).
* ``config.yaml``: the resolved :class:`EvalConfig` and the model config used.

Priors: split lines that carry offsets use them (``use_split_offsets``); lines without get an
initial pose drawn per frame from ``sample.init`` (``--init-seed``, the box
``--init-lateral/--init-longitudinal/--init-yaw``, by default the paper's +-10 m, +-10 m,
+-30 deg), a pure function of the seed and the frame key.

Scale-out: under ``torchrun`` (``WORLD_SIZE > 1``) every rank takes the frames
``rank::world_size``, and rank 0 gathers the per-frame records and writes the files, so the
metrics equal those of a single process.

The module also holds what training shares with evaluation: the process-group setup
(:func:`setup_distributed`), moving a batch to a device (:func:`sample_to`), the camera-axes
errors of a pose (:func:`frame_errors`) and the per-frame runner (:func:`run_frames`).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sibcl_fg.config import (
    ConfigError,
    atomic_write_text,
    deep_merge,
    from_dict,
    parse_overrides,
    save_config,
    to_dict,
)
from sibcl_fg.data.build import SampleConfig, frame_key
from sibcl_fg.data.sample import Sample
from sibcl_fg.eval.metrics import metrics_dict, print_table, table_header, table_row

log = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "sibcl_default.pt"
"""The bundled default model, used when no ``--checkpoint`` is given."""

CSV_COLUMNS: tuple[str, ...] = (
    "index",  # position of the frame in the split (0-based, after blank / comment lines)
    "frame_id",  # <date>/<drive>/<frame>.png (the split line's key)
    "init_lateral_m",
    "init_longitudinal_m",
    "init_yaw_deg",
    "lateral_m",  # final errors, signed: + = estimate right of / ahead of the true camera
    "longitudinal_m",
    "yaw_deg",  # wrapped estimate - truth, deg (counter-clockwise positive)
    "failed",  # 0 / 1: the solver's failed flag (too few valid points, non-finite values)
    "cov_ee",  # covariance of the estimate: east m^2
    "cov_en",  # east-north m^2
    "cov_ey",  # east-yaw m rad
    "cov_nn",  # north m^2
    "cov_ny",  # north-yaw m rad
    "cov_yy",  # yaw rad^2
    "est_lat_deg",  # estimated IMU position, WGS84 deg
    "est_lon_deg",
    "est_yaw_deg",  # estimated IMU heading, deg, 0 = east, counter-clockwise (OXTS yaw)
    "gt_lat_deg",  # true IMU position (GPS), WGS84 deg
    "gt_lon_deg",
    "gt_yaw_deg",
    "gafe_ms",  # per-frame share of the batch's GaFE time
    "lm_ms",  # per-frame share of the batch's LM time
    "east_m",  # final error in the map frame: estimate - truth of the IMU position, east (m)
    "north_m",  # north (m)
    "gt_heading_deg",  # true camera heading, deg, 0 = east, counter-clockwise
    "quality",  # fix quality in [0, 1] (search peak mass; 1 in the paper's mode)
    "cost",  # final weighted LM cost
    "search_ms",  # per-frame share of the batch's search time
    "peak_mass",  # search probability mass around its best peak (quality feature)
    "cost_mean",  # final LM cost per valid point (quality feature)
)


# --------------------------------------------------------------------------- distributed
@dataclass
class DistContext:
    """Rank, world size and device of this process (``world_size == 1`` without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False  # this context initialised the process group (and destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.distributed:
            torch.distributed.barrier()

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (in rank order) on every rank; ``[obj]`` when not distributed."""
        if not self.distributed:
            return [obj]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
            self.owns_group = False


def resolve_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"``: ``cuda:<local_rank>`` when CUDA is available, else CPU; else ``device``."""
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
    return dev


def setup_distributed(device: str = "auto") -> DistContext:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` (``env://``; nccl on CUDA, gloo
    on CPU); otherwise a single-process context. Call ``.close()`` at the end."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    dev = resolve_device(device, local)
    if world <= 1:
        return DistContext(0, 1, 0, dev, False)
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, init_method="env://")
        owns = True
    return DistContext(dist.get_rank(), dist.get_world_size(), local, dev, owns)


# --------------------------------------------------------------------------- batches
def sample_to(sample: Sample, device: torch.device | str) -> Sample:
    """A copy of a (batched) Sample with every tensor and geometry wrapper on ``device``."""
    kw = {}
    for f in fields(sample):
        v = getattr(sample, f.name)
        if isinstance(v, torch.Tensor) or (hasattr(v, "to") and not isinstance(v, dict)):
            v = v.to(device)
        kw[f.name] = v
    return Sample(**kw)


def frame_errors(batch: Sample, pose: torch.Tensor) -> dict[str, np.ndarray]:
    """Signed per-frame errors of IMU poses ``pose`` (B, 3) (east, north, yaw rad) against the
    batch's truth: ``lateral`` / ``longitudinal`` (m) = the camera position error along the true
    camera's right / forward axes on the ground, ``yaw_deg`` = wrapped yaw difference (deg)."""
    from sibcl_fg.geometry.map_pose import MapPose, heading_of, lateral_longitudinal
    from sibcl_fg.geometry.pose import wrap_angle

    gt = batch.pose_gt
    est = MapPose(pose.detach().to(device=gt.device, dtype=gt.dtype).reshape(gt.data.shape))
    T_gt = batch.T_cam2enu(gt)
    T_est = batch.T_cam2enu(est)
    heading = heading_of(T_gt.R, 2)
    lat, lon = lateral_longitudinal(T_est.t[..., :2] - T_gt.t[..., :2], heading)
    yaw = torch.rad2deg(wrap_angle(est.yaw - gt.yaw))
    d_en = est.xy - gt.xy

    def np1(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().double().numpy().reshape(-1)

    return {
        "lateral": np1(lat),
        "longitudinal": np1(lon),
        "yaw_deg": np1(yaw),
        "east": np1(d_en[..., 0]),
        "north": np1(d_en[..., 1]),
        "heading_deg": np1(torch.rad2deg(heading)),
    }


def _frame_keys(ids: dict[str, Any], n: int) -> list[str]:
    if "key" in ids:
        return [str(k) for k in ids["key"]]
    return [frame_key({k: v[i] for k, v in ids.items()}) for i in range(n)]


def _latlon(batch: Sample, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame (east, north) (B, 2) -> WGS84 (lat, lon) deg with each sample's
    georeference (scaled Mercator at ``sat_center_latlon``, origin there)."""
    from sibcl_fg.geometry.geodesy import LocalFrame

    ref = batch.sat_center_latlon.detach().cpu().double().numpy().reshape(-1, 2)
    lat = np.empty(len(xy))
    lon = np.empty(len(xy))
    for i, (la0, lo0) in enumerate(ref):
        la, lo, _ = LocalFrame(float(la0), float(lo0)).to_latlon(np.asarray(xy[i], np.float64))
        lat[i], lon[i] = float(la), float(lo)
    return lat, lon


def _as_numpy(x: Any, shape: tuple[int, ...], fill: float) -> np.ndarray:
    if x is None:
        return np.full(shape, fill)
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64).reshape(shape)


def records_of_batch(
    batch: Sample, pred: dict[str, Any], indices: Sequence[int], loss: float | None = None
) -> list[dict[str, Any]]:
    """One plain record per frame (the :data:`CSV_COLUMNS` plus ``loss``) from a CPU batch
    and the model's output."""
    n = len(indices)
    pose = pred["pose"].detach().cpu().double().reshape(n, 3)
    final = frame_errors(batch, pose)
    init = frame_errors(batch, batch.pose_init.data)
    failed = _as_numpy(pred.get("failed"), (n,), 0.0) != 0
    cov = _as_numpy(pred.get("covariance"), (n, 3, 3), float("nan"))
    timing = pred.get("timing") or {}

    def per_frame_ms(key: str) -> float | None:
        v = timing.get(key)
        if v is None:
            return None
        v = float(v.detach().sum()) if isinstance(v, torch.Tensor) else float(v)
        return v / max(n, 1)

    gafe, lm = per_frame_ms("gafe_ms"), per_frame_ms("lm_ms")
    search_ms = per_frame_ms("search_ms")
    quality = _as_numpy(pred.get("quality"), (n,), float("nan"))
    cost = _as_numpy(pred.get("cost"), (n,), float("nan"))
    peak_mass = _as_numpy(pred.get("peak_mass"), (n,), float("nan"))
    cost_mean = _as_numpy(pred.get("cost_mean"), (n,), float("nan"))
    est_lat, est_lon = _latlon(batch, pose[:, :2].numpy())
    gt_pose = batch.pose_gt.data.detach().cpu().double().reshape(n, 3).numpy()
    gt_lat, gt_lon = _latlon(batch, gt_pose[:, :2])
    keys = _frame_keys(batch.ids, n)
    out = []
    for i in range(n):
        c = cov[i]
        out.append({
            "index": int(indices[i]),
            "frame_id": keys[i],
            "init_lateral_m": float(init["lateral"][i]),
            "init_longitudinal_m": float(init["longitudinal"][i]),
            "init_yaw_deg": float(init["yaw_deg"][i]),
            "lateral_m": float(final["lateral"][i]),
            "longitudinal_m": float(final["longitudinal"][i]),
            "yaw_deg": float(final["yaw_deg"][i]),
            "failed": int(failed[i]),
            "cov_ee": float(c[0, 0]),
            "cov_en": float(c[0, 1]),
            "cov_ey": float(c[0, 2]),
            "cov_nn": float(c[1, 1]),
            "cov_ny": float(c[1, 2]),
            "cov_yy": float(c[2, 2]),
            "est_lat_deg": float(est_lat[i]),
            "est_lon_deg": float(est_lon[i]),
            "est_yaw_deg": math.degrees(float(pose[i, 2])),
            "gt_lat_deg": float(gt_lat[i]),
            "gt_lon_deg": float(gt_lon[i]),
            "gt_yaw_deg": math.degrees(float(gt_pose[i, 2])),
            "gafe_ms": gafe,
            "lm_ms": lm,
            "east_m": float(final["east"][i]),
            "north_m": float(final["north"][i]),
            "gt_heading_deg": float(final["heading_deg"][i]),
            "quality": float(quality[i]),
            "cost": float(cost[i]),
            "search_ms": search_ms,
            "peak_mass": float(peak_mass[i]),
            "cost_mean": float(cost_mean[i]),
            "loss": loss,
        })  # fmt: skip
    return out


@torch.no_grad()
def run_frames(
    model: torch.nn.Module,
    dataset: torch.utils.data.Dataset,
    indices: Sequence[int],
    device: torch.device | str = "cpu",
    batch_size: int = 1,
    num_workers: int = 0,
    with_loss: bool = False,
    progress: bool = False,
    desc: str = "eval",
) -> list[dict[str, Any]]:
    """Run ``model`` (in eval mode, no gradients) on ``dataset[indices]``; one record per frame
    (see :func:`records_of_batch`), in ``indices`` order. ``with_loss`` adds the batch's
    ``model.loss(batch, pred)["total"]`` to its records."""
    from torch.utils.data import Subset
    from tqdm import tqdm

    from sibcl_fg.data.registry import make_loader

    indices = [int(i) for i in indices]
    if not indices:
        return []
    was_training = model.training
    model.eval()
    loader = make_loader(Subset(dataset, indices), batch_size, shuffle=False,
                         num_workers=num_workers)  # fmt: skip
    records: list[dict[str, Any]] = []
    pos = 0
    bar = tqdm(total=len(indices), desc=desc, unit="frame", disable=None if progress else True)
    try:
        for batch in loader:
            n = int(batch.image.shape[0])
            pred = model(sample_to(batch, device))
            loss = None
            if with_loss:
                loss = float(model.loss(sample_to(batch, device), pred)["total"].detach())
            records.extend(records_of_batch(batch, pred, indices[pos : pos + n], loss))
            pos += n
            bar.update(n)
    finally:
        bar.close()
        model.train(was_training)
    return records


def metrics_of_records(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`metrics_dict` of per-frame records (final and initial errors, failures, times)."""

    def col(name: str) -> np.ndarray:
        return np.array([np.nan if r[name] is None else r[name] for r in records], np.float64)

    def ms(name: str) -> np.ndarray | None:
        return None if any(r[name] is None for r in records) or not records else col(name)

    return metrics_dict(
        col("lateral_m"),
        col("longitudinal_m"),
        col("yaw_deg"),
        failed=col("failed") != 0,
        gafe_ms=ms("gafe_ms"),
        lm_ms=ms("lm_ms"),
        init_lateral=col("init_lateral_m"),
        init_longitudinal=col("init_longitudinal_m"),
        init_yaw_deg=col("init_yaw_deg"),
    )


def per_frame_csv(records: Sequence[dict[str, Any]]) -> str:
    """The ``per_frame.csv`` text: header :data:`CSV_COLUMNS`, one row per record."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in records:
        row = []
        for c in CSV_COLUMNS:
            v = r[c]
            if v is None:
                row.append("")
            elif isinstance(v, float):
                # lat / lon need float64 (1e-10 deg ~ 1e-5 m); the rest is float32 math
                row.append(f"{v:.12g}" if c.endswith(("_lat_deg", "_lon_deg")) else f"{v:.7g}")
            else:
                row.append(str(v))
        w.writerow(row)
    return buf.getvalue()


def read_per_frame_csv(path: str | Path) -> list[dict[str, Any]]:
    """Parse a ``per_frame.csv`` back into records (numbers as float/int, "" as None)."""
    out = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            rec: dict[str, Any] = {}
            for k, v in row.items():
                if k in ("frame_id",):
                    rec[k] = v
                elif v == "":
                    rec[k] = None
                elif k in ("index", "failed"):
                    rec[k] = int(v)
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out


def read_run(run_dir: str | Path, need: Sequence[str] = ()) -> list[dict[str, Any]]:
    """The per-frame records of an ``evaluate`` output folder; :class:`DataError` naming the
    file when it is missing or lacks a column of ``need`` (written by an older version)."""
    from sibcl_fg.errors import DataError

    path = Path(run_dir) / "per_frame.csv"
    if not path.is_file():
        raise DataError(f"{path}: not found (expected an `sibcl-fg evaluate` output folder)")
    rows = read_per_frame_csv(path)
    missing = [c for c in need if rows and rows[0].get(c) is None]
    if missing:
        raise DataError(f"{path}: no {' / '.join(missing)} column (an older version wrote it)")
    return rows


# --------------------------------------------------------------------------- config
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


def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """``checkpoint`` as given, else the bundled default model, else a clear error."""
    if checkpoint is not None and str(checkpoint) != "":
        return Path(checkpoint)
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT
    raise FileNotFoundError(
        f"no --checkpoint given and the bundled default model {DEFAULT_CHECKPOINT} does not "
        "exist; train one with `sibcl-fg train --config configs/sibcl_light.yaml --out DIR` "
        "and pass --checkpoint DIR/best.pt"
    )


def _model_config(ckpt: dict[str, Any], overrides: dict[str, Any]) -> Any:
    from sibcl_fg.checkpoint import CheckpointError
    from sibcl_fg.models import ModelConfig

    merged = deep_merge(dict(ckpt["model_config"]), overrides)
    try:
        return from_dict(ModelConfig, merged, prefix="model")
    except (ConfigError, TypeError) as err:
        raise CheckpointError(f"model config of the checkpoint + overrides: {err}") from err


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
    from sibcl_fg.checkpoint import load_checkpoint, load_state_checked
    from sibcl_fg.data.registry import make_dataset

    ckpt_path = resolve_checkpoint(checkpoint)
    ckpt = load_checkpoint(ckpt_path, map_location="cpu")
    cfg = resolve_eval_config(data_root, split_file, ckpt_path, ckpt, init_seed, init_lateral_m,
                              init_longitudinal_m, init_yaw_deg, overrides)  # fmt: skip
    ctx = setup_distributed(cfg.device)
    try:
        if model_factory is None:
            from sibcl_fg.models import SIBCLModel

            model_factory = SIBCLModel
        model_cfg = _model_config(ckpt, cfg.model)
        model = model_factory(model_cfg)
        diffs = load_state_checked(model, ckpt, model_cfg, source=ckpt_path)
        if diffs and ctx.is_main:
            log.info("model config differs from the checkpoint's: %s", "; ".join(diffs))
        model.to(ctx.device).eval()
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
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
            atomic_write_text(out / "per_frame.csv", per_frame_csv(merged))
            save_config({"eval": to_dict(cfg), "model": to_dict(model_cfg)}, out)
            if print_results:
                print(table_header())
                print(table_row(metrics, name))
                print_table({name: metrics}, title=f"Table I - {Path(cfg.split).name}")
        ctx.barrier()
        return metrics
    finally:
        ctx.close()


__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_CHECKPOINT",
    "DistContext",
    "EvalConfig",
    "evaluate",
    "frame_errors",
    "metrics_of_records",
    "per_frame_csv",
    "read_per_frame_csv",
    "records_of_batch",
    "resolve_checkpoint",
    "resolve_device",
    "resolve_eval_config",
    "run_frames",
    "sample_to",
    "setup_distributed",
]
