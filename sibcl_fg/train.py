"""``sibcl-fg train``: Adam on the SIBCL losses, checkpoints, validation, resume, torchrun.

``train(cfg, out_dir, resume=False)`` writes into ``out_dir``:

* ``config.yaml``: the resolved :class:`TrainConfig` (the one ``--resume`` reuses when no
  ``--config`` is given);
* ``log.jsonl``: one JSON object a line; ``{"kind": "train", "step", "epoch", "loss",
  "rprb", "pab", "beta", "lr", "grad_norm", "skipped", "step_s", "time"}`` every ``log_every``
  optimizer steps (losses averaged over the ranks; ``time`` = seconds since this process
  started, ``step_s`` = seconds of the last step) and ``{"kind": "val", "step", "epoch",
  "score", "best", "metric", "time", "val": metrics_dict}`` after every validation;
* ``last.pt`` every ``checkpoint_every`` steps and at the end, ``best.pt`` whenever the
  validation score improves (lower is better: the median camera position error in metres, or
  the mean validation loss), both written atomically (``sibcl_fg.checkpoint``).

Resume (``resume=True``): the model, the optimizer, the step, the epoch and the position in it,
the best score and each rank's RNG state come from ``out_dir/last.pt``; log lines after that
step (written before an interruption) are dropped. The batch order is a pure function of
``(seed, epoch)`` (a ``DistributedSampler``, also in a single process), so a resumed run sees
the batches an uninterrupted run would have seen. ``max_time_s`` ends a run cleanly (with
``last.pt``) before a session's time limit; run again with ``--resume`` to continue.

Scale-out: under ``torchrun --nproc_per_node N`` (``WORLD_SIZE > 1``) the model is wrapped in
``DistributedDataParallel`` (gloo on CPU, nccl on CUDA, ``env://``), every rank reads its shard
of the training split (``make_loader(distributed=True)``), validation frames are sharded and
gathered, and only rank 0 writes files. ``batch_size`` is per process.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from sibcl_fg.config import ConfigError, deep_merge, save_config
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.io import atomic_write_text
from sibcl_fg.models import ModelConfig

log = logging.getLogger(__name__)


@dataclass
class DataConfig:
    """Which dataset and splits to train on, and how samples are assembled."""

    dataset: str = "kitti"  # a name in sibcl_fg.data.registry.DATASETS (kitti, ford)
    root: Path = Path("data/KITTI")  # the dataset root
    train_split: str = "train"  # split file path or name (KITTI: <root>/<name>_files.txt)
    val_split: str | None = "val"  # None or "": no validation (best.pt is then not written)
    layout: str | None = "patches"  # KITTI-CVL satellite layout: patches | grid | tiles
    sample: SampleConfig = field(default_factory=SampleConfig)  # image / crop sizes, points
    options: dict[str, Any] = field(default_factory=dict)  # more dataset config keys, all splits
    train_options: dict[str, Any] = field(default_factory=dict)  # training split only (augment)
    # m: validation keeps the paper's protocol (crop at the GPS point) whatever
    # sample.crop_jitter_m the training split uses
    val_crop_jitter_m: float = 0.0


@dataclass
class OptimConfig:
    """Adam."""

    lr: float = 1e-5  # paper: 1e-5 (VGG from ImageNet); the light model from scratch: ~1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float = 0.0  # max global gradient norm (0: no clipping)


@dataclass
class TrainConfig:
    """Everything ``sibcl-fg train`` needs (``configs/*.yaml`` + ``key=value`` overrides)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    batch_size: int = 3  # frames per optimizer step and process (paper: 3)
    epochs: int = 10  # passes over the training split
    max_steps: int | None = None  # stop after this many optimizer steps (before `epochs`)
    max_time_s: float | None = None  # s, stop cleanly (last.pt) after this much wall time
    num_workers: int = 0  # DataLoader worker processes per rank
    seed: int = 0  # model init, batch order, per-rank RNGs
    log_every: int = 10  # steps between log.jsonl lines
    val_every: int = 0  # steps between validations (0: at the end of each epoch)
    val_max_frames: int | None = 200  # validate on the first N frames of val_split
    val_batch_size: int = 1
    best_metric: Literal["position_median_m", "loss"] = "position_median_m"
    checkpoint_every: int = 200  # steps between last.pt writes (and at the end)
    device: str = "auto"  # auto | cpu | cuda
    find_unused_parameters: bool = True  # DDP: tolerate parameters without gradient
    init_weights: str | None = None  # a checkpoint whose weights a new run starts from
    amp: Literal["off", "bf16"] = "off"  # bf16 autocast of the feature network (GPU); solver fp32

    def __post_init__(self) -> None:
        # a run that cannot take a single step would write an untrained last.pt
        if self.epochs < 1:
            raise ConfigError(f"epochs: must be >= 1, got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps: must be >= 1 (or null: no limit), got {self.max_steps}")


# --------------------------------------------------------------------------- helpers
def seed_everything(seed: int) -> None:
    """Seed ``random``, numpy's global RNG and torch (CPU and CUDA)."""
    seed = int(seed) % 2**32
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def split_dataset_config(data: DataConfig, split: str, train: bool) -> dict[str, Any]:
    """The dataset config dict of one split (``make_dataset(data.dataset, ...)``)."""
    sample = data.sample
    if not train:
        sample = dataclasses.replace(sample, crop_jitter_m=float(data.val_crop_jitter_m))
    d: dict[str, Any] = {"root": data.root, "split": split, "sample": sample}
    if data.layout is not None:
        d["layout"] = data.layout
    d = deep_merge(d, dict(data.options))
    if train:
        d = deep_merge(d, dict(data.train_options))
    return d


class LossModule(torch.nn.Module):
    """``forward(batch) -> model.loss(batch, model(batch))``: forward and loss in one call, so
    DistributedDataParallel sees every parameter the loss uses."""

    def __init__(self, model: torch.nn.Module, amp: str = "off") -> None:
        super().__init__()
        self.model = model
        self.amp = amp

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        if self.amp == "bf16":
            device_type = batch.image.device.type
            # the model runs its search, solver and loss in fp32 inside (autocast off there)
            with torch.autocast(device_type=device_type, dtype=torch.bfloat16):
                pred = self.model(batch)
        else:
            pred = self.model(batch)
        return self.model.loss(batch, pred)


def _float(x: Any) -> float | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        x = x.detach().float().mean().item()
    return float(x)


RUN_FILES = ("last.pt", "best.pt", "log.jsonl")
"""The files of a training run in its output folder."""


def _guard_out_dir(out: Path, resume: bool, force: bool) -> list[Path]:
    """The run files already in ``out``; raises ``OutputError`` when there are some and the
    run neither resumes nor is forced (a new run would overwrite or mix with them)."""
    from sibcl_fg.errors import OutputError

    found = [out / name for name in RUN_FILES if (out / name).exists()]
    if found and not resume and not force:
        raise OutputError(
            f"{out}: holds a training run ({', '.join(p.name for p in found)}); "
            "use --resume to continue it, --force to replace it, or another --out"
        )
    return found


def _truncate_log(path: Path, step: int) -> None:
    """Drop the lines of ``log.jsonl`` after ``step`` (written after the last checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except ValueError:
            continue
    atomic_write_text(path, "".join(f"{line}\n" for line in keep))


def _position_median(records: list[dict[str, Any]]) -> float:
    """Median camera position error (m) of per-frame records (non-finite -> inf)."""
    d = [math.hypot(r["lateral_m"], r["longitudinal_m"]) for r in records]
    d = [v if math.isfinite(v) else math.inf for v in d]
    return float(np.median(d)) if d else math.inf


# --------------------------------------------------------------------------- train
def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    model_factory: Callable[[Any], torch.nn.Module] | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Train (or resume) into ``out_dir`` (see the module docstring); returns a summary dict
    ``{"step", "epoch", "best_val", "stopped", "last", "best", "out_dir"}``.

    Without ``resume``, an ``out_dir`` that already holds a run (``last.pt``, ``best.pt`` or
    ``log.jsonl``) raises ``OutputError`` before anything is read or written; ``force``
    removes those files instead (when the new run starts writing).

    ``model_factory`` builds the model from ``cfg.model`` (default ``SIBCLModel``); the model
    must provide ``forward(batch) -> dict`` with ``"pose"`` and ``loss(batch, pred) -> dict``
    with a differentiable ``"total"``.
    """
    from sibcl_fg.evaluate import setup_distributed

    ctx = setup_distributed(cfg.device)
    try:
        return _train(cfg, Path(out_dir), resume, model_factory, progress, ctx, force)
    finally:
        ctx.close()


def _train(
    cfg: TrainConfig,
    out: Path,
    resume: bool,
    model_factory: Callable[[Any], torch.nn.Module] | None,
    progress: bool,
    ctx: Any,
    force: bool = False,
) -> dict[str, Any]:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel
    from torch.utils.data import DistributedSampler, Subset
    from tqdm import tqdm

    from sibcl_fg.checkpoint import (
        load_checkpoint,
        load_state_checked,
        rng_state,
        save_checkpoint,
        set_rng_state,
    )
    from sibcl_fg.data.registry import make_dataset, make_loader, set_epoch
    from sibcl_fg.evaluate import metrics_of_records, run_frames

    t_start = time.perf_counter()
    if cfg.batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {cfg.batch_size}")
    old_run = _guard_out_dir(out, resume, force)  # before any work
    if model_factory is None:
        from sibcl_fg.models import SIBCLModel

        model_factory = SIBCLModel
    device = ctx.device
    rank, world = ctx.rank, ctx.world_size

    # ---- data (first: a bad root or split fails before any file is written)
    train_ds = make_dataset(cfg.data.dataset,
                            split_dataset_config(cfg.data, cfg.data.train_split, True))  # fmt: skip
    val_ds = None
    if cfg.data.val_split:
        vd = split_dataset_config(cfg.data, cfg.data.val_split, False)
        if cfg.val_max_frames is not None and cfg.data.dataset == "kitti":
            vd["max_frames"] = int(cfg.val_max_frames)
        val_ds = make_dataset(cfg.data.dataset, vd)

    # ---- model, optimizer
    seed_everything(cfg.seed)  # identical initial weights on every rank
    model = model_factory(cfg.model).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                 weight_decay=cfg.optim.weight_decay)  # fmt: skip
    if cfg.init_weights and not resume:  # fine-tune: the weights only, a fresh optimizer
        src = Path(cfg.init_weights)
        load_state_checked(model, load_checkpoint(src, map_location="cpu"), None, source=src)
        if ctx.is_main:
            log.info("initial weights from %s", src)
    step = epoch = batch_in_epoch = 0
    best_val: float | None = None
    last_path, best_path, log_path = out / "last.pt", out / "best.pt", out / "log.jsonl"
    rng_restored = False
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"--resume: {last_path} not found (nothing to resume)")
        ckpt = load_checkpoint(last_path, map_location="cpu")
        load_state_checked(model, ckpt, cfg.model, source=last_path)
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
        step, epoch = int(ckpt["step"]), int(ckpt["epoch"])
        batch_in_epoch = int(ckpt.get("batch_in_epoch", 0))
        best_val = ckpt.get("best_val")
        same_layout = ckpt.get("world_size") == world and ckpt.get("batch_size") == cfg.batch_size
        if batch_in_epoch and not same_layout:
            log.warning("resume with another world size / batch size: epoch %d restarts", epoch)
            batch_in_epoch = 0
        rngs = ckpt.get("rng") or []
        if rank < len(rngs) and rngs[rank] is not None:
            set_rng_state(rngs[rank])
            rng_restored = True
        del ckpt
        if ctx.is_main:
            log.info("resumed from %s at step %d (epoch %d)", last_path, step, epoch)
    if not rng_restored:
        seed_everything(cfg.seed + 7919 * (rank + 1) + step)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if resume:
            _truncate_log(log_path, step)
        elif old_run:  # --force: the new run replaces the old one, never mixes with it
            log.warning("--force: removing the earlier run's %s in %s",
                        ", ".join(p.name for p in old_run), out)  # fmt: skip
            for path in old_run:
                path.unlink(missing_ok=True)
        save_config(cfg, out)
    ctx.barrier()

    net: torch.nn.Module = LossModule(model, cfg.amp)
    if ctx.distributed:
        net = DistributedDataParallel(
            net,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters,
        )

    def epoch_loader(ep: int, skip: int):
        """The rank's batches of epoch ``ep`` after the first ``skip`` (resume)."""
        if skip == 0:
            loader = make_loader(train_ds, cfg.batch_size, shuffle=True,
                                 num_workers=cfg.num_workers, seed=cfg.seed, distributed=True,
                                 num_replicas=world, rank=rank)  # fmt: skip
            set_epoch(loader, ep)
            return loader
        sampler = DistributedSampler(train_ds, num_replicas=world, rank=rank, shuffle=True,
                                     seed=cfg.seed)  # fmt: skip
        sampler.set_epoch(ep)
        rest = list(sampler)[skip * cfg.batch_size :]
        if hasattr(train_ds, "set_epoch"):
            train_ds.set_epoch(ep)
        return make_loader(Subset(train_ds, rest), cfg.batch_size, shuffle=False,
                           num_workers=cfg.num_workers, seed=cfg.seed + ep)  # fmt: skip

    per_epoch = math.ceil(math.ceil(len(train_ds) / world) / cfg.batch_size)
    total = per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total = min(total, int(cfg.max_steps))

    def write_log(entry: dict[str, Any]) -> None:
        if ctx.is_main:
            with open(log_path, "a") as f:
                f.write(json.dumps(entry) + "\n")

    def checkpoint(path: Path) -> None:
        states = ctx.gather(rng_state())  # every rank joins
        if ctx.is_main:
            save_checkpoint(path, model, cfg.model, optimizer=optimizer, epoch=epoch,
                            step=step, batch_in_epoch=batch_in_epoch, best_val=best_val,
                            train_config=cfg, rng=states, world_size=world,
                            batch_size=cfg.batch_size)  # fmt: skip
        ctx.barrier()

    def validate() -> None:
        nonlocal best_val
        if val_ds is None:
            return
        n_val = len(val_ds) if cfg.val_max_frames is None else min(len(val_ds), cfg.val_max_frames)
        indices = list(range(n_val))[rank::world]
        recs = run_frames(model, val_ds, indices, device, cfg.val_batch_size, cfg.num_workers,
                          with_loss=cfg.best_metric == "loss")  # fmt: skip
        recs = sorted((r for part in ctx.gather(recs) for r in part), key=lambda r: r["index"])
        metrics = metrics_of_records(recs)
        if cfg.best_metric == "loss":
            losses = [r["loss"] for r in recs if r["loss"] is not None]
            score = float(np.mean(losses)) if losses else math.inf
        else:
            score = _position_median(recs)
        improved = math.isfinite(score) and (best_val is None or score < best_val)
        if improved:
            best_val = score
        write_log({"kind": "val", "step": step, "epoch": epoch, "metric": cfg.best_metric,
                   "score": score, "best": best_val, "improved": improved,
                   "time": time.perf_counter() - t_start, "val": metrics})  # fmt: skip
        if improved:
            checkpoint(best_path)

    bar = tqdm(total=total, initial=min(step, total), desc="train", unit="step",
               disable=None if (progress and ctx.is_main) else True)  # fmt: skip
    stopped = "epochs"
    last_val_step = -1
    skipped = 0
    acc: dict[str, list[float]] = {}
    net.train()
    done = cfg.max_steps is not None and step >= cfg.max_steps
    if done:
        stopped = "max_steps"
    while not done and epoch < cfg.epochs:
        loader = epoch_loader(epoch, batch_in_epoch)
        for batch in loader:
            t0 = time.perf_counter()
            losses = net(batch.to(device))
            loss = losses["total"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            max_norm = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else math.inf
            grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            if torch.isfinite(grad_norm):  # equal on every rank (gradients are all-reduced)
                optimizer.step()
            else:
                skipped += 1
                log.warning("step %d: non-finite gradient norm, update skipped", step)
            step += 1
            batch_in_epoch += 1
            bar.update(1)
            for k, v in losses.items():
                f = _float(v)
                if f is not None:
                    acc.setdefault(k, []).append(f)
            acc.setdefault("grad_norm", []).append(float(grad_norm))
            if step % max(cfg.log_every, 1) == 0 or step == 1:
                keys = sorted(acc)
                vals = torch.tensor([float(np.mean(acc[k])) for k in keys], dtype=torch.float64)
                if ctx.distributed:
                    dist.all_reduce(vals)
                    vals /= world
                entry = {"kind": "train", "step": step, "epoch": epoch}
                for k, v in zip(keys, vals.tolist(), strict=True):
                    entry["loss" if k == "total" else k] = v
                entry.update({"lr": optimizer.param_groups[0]["lr"], "skipped": skipped,
                              "step_s": time.perf_counter() - t0,
                              "time": time.perf_counter() - t_start})  # fmt: skip
                write_log(entry)
                bar.set_postfix(loss=f"{entry.get('loss', float('nan')):.4g}")
                acc = {}
            if cfg.val_every > 0 and step % cfg.val_every == 0:
                validate()
                last_val_step = step
            if cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0:
                checkpoint(last_path)
            if cfg.max_steps is not None and step >= cfg.max_steps:
                stopped, done = "max_steps", True
            elif cfg.max_time_s is not None:
                flag = torch.tensor(
                    [time.perf_counter() - t_start > cfg.max_time_s], dtype=torch.int32
                )
                if ctx.distributed:
                    dist.broadcast(flag, 0)
                if bool(flag.item()):
                    stopped, done = "max_time", True
            if done:
                break
        if done:
            break
        if cfg.val_every == 0:
            validate()
            last_val_step = step
        epoch += 1
        batch_in_epoch = 0
    bar.close()
    if stopped != "max_time" and last_val_step != step and step > 0:
        validate()
    checkpoint(last_path)
    summary = {
        "step": step,
        "epoch": epoch,
        "best_val": best_val,
        "best_metric": cfg.best_metric,
        "stopped": stopped,
        "last": str(last_path),
        "best": str(best_path) if best_path.is_file() else None,
        "out_dir": str(out),
        "world_size": world,
        "time_s": time.perf_counter() - t_start,
    }
    if ctx.is_main:
        log.info("training stopped (%s) at step %d: %s", stopped, step, summary)
    return summary


def load_train_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()
) -> TrainConfig:
    """``TrainConfig`` from a YAML file and ``key=value`` overrides (strict keys)."""
    from sibcl_fg.config import load_config

    return load_config(TrainConfig, path, overrides)


__all__ = [
    "DataConfig",
    "LossModule",
    "OptimConfig",
    "TrainConfig",
    "load_train_config",
    "seed_everything",
    "split_dataset_config",
    "train",
]
