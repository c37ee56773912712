"""The training configuration: :class:`TrainConfig` and its parts, loaded from YAML.

``configs/*.yaml`` hold a :class:`TrainConfig` as nested mappings; :func:`load_train_config`
reads one with strict keys and ``key=value`` overrides (``sibcl_fg.config``). A config that
could not take a single optimizer step is refused when it is built, naming the key.
:func:`split_dataset_config` turns :class:`DataConfig` into the dataset config of one split.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from sibcl_fg.config import ConfigError, check_range, deep_merge, from_dict, load_config, to_dict
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.models import ModelConfig
from sibcl_fg.solver.lm import MAX_ITERATIONS

MAX_CROP_JITTER_M = 100.0
"""m: the largest ``data.val_crop_jitter_m`` (``data.sample.crop_jitter_m`` has the same)."""
MAX_BATCH_SIZE = 4096
"""The largest ``batch_size`` / ``val_batch_size`` (frames a step; more cannot fit memory)."""
MAX_WORKERS = 256
"""The most DataLoader worker processes a rank (``num_workers``)."""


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
    # keys of ``sample`` the validation split takes other values of, e.g. the paper's
    # evaluation sizes {n_points: 5000, sat_size_px: 512} while training uses cheap ones
    # (a model is chosen by the score it will be evaluated with); {}: the training's
    val_sample: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # the bound of sample.crop_jitter_m, which the validation split gets this value as
        check_range("val_crop_jitter_m", self.val_crop_jitter_m, ge=0, le=MAX_CROP_JITTER_M)
        if "crop_jitter_m" in self.val_sample:
            raise ConfigError("data.val_sample.crop_jitter_m: set data.val_crop_jitter_m instead")
        self.validation_sample()  # unknown keys and bad values raise here, naming the key

    def validation_sample(self) -> SampleConfig:
        """The validation split's :class:`SampleConfig`: ``sample`` with ``val_sample`` and
        ``val_crop_jitter_m`` applied."""
        merged = deep_merge(to_dict(self.sample), dict(self.val_sample))
        merged["crop_jitter_m"] = float(self.val_crop_jitter_m)
        try:
            return from_dict(SampleConfig, merged)
        except ConfigError as err:  # "sample.n_points: ..." -> "val_sample.n_points: ..."
            msg = str(err)
            msg = msg[len("sample.") :] if msg.startswith("sample.") else msg
            raise ConfigError(f"val_sample{'.' if ':' in msg.split()[0] else ': '}{msg}") from err


@dataclass
class OptimConfig:
    """Adam."""

    lr: float = 1e-5  # paper: 1e-5 (VGG from ImageNet); the light model from scratch: ~1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float = 0.0  # max global gradient norm (0: no clipping)
    # 0: off. Else validation and best.pt use an exponential moving average of the weights,
    # p_ema <- d p_ema + (1 - d) p after every update (started at the run's first weights;
    # time constant 1 / (1 - d) steps): at a small batch the last weights wander
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        # checked here, not by torch.optim.Adam once the data and the model are loaded
        check_range("lr", self.lr, gt=0)
        for i, beta in enumerate(self.betas):
            if not 0 <= beta < 1:  # Adam's moving averages need a decay below 1 (NaN fails)
                raise ConfigError(f"betas[{i}]: must be >= 0 and < 1, got {beta!r}")
        check_range("weight_decay", self.weight_decay, ge=0)
        check_range("grad_clip", self.grad_clip, ge=0)
        if not 0 <= self.ema_decay < 1:  # NaN fails too
            raise ConfigError(f"ema_decay: must be >= 0 and < 1 (0: off), got {self.ema_decay!r}")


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
    # LM iterations a level in validation (null: the model's, i.e. training's few); the bundle
    # runs 20 at test time, and a checkpoint ranks differently at 5 than at 20
    val_solver_iterations: int | None = None
    # what best.pt is chosen on: the pooled median position error, the worst drive's median
    # (a town that gets worse cannot hide behind the others), or the validation loss
    best_metric: Literal["position_median_m", "worst_drive_position_m", "loss"] = (
        "position_median_m"
    )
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
        check_range("batch_size", self.batch_size, ge=1, le=MAX_BATCH_SIZE)
        check_range("max_time_s", self.max_time_s, gt=0, none_ok=True)
        check_range("num_workers", self.num_workers, ge=0, le=MAX_WORKERS)
        check_range("log_every", self.log_every, ge=1)
        check_range("val_every", self.val_every, ge=0)  # 0: at the end of each epoch
        check_range("val_max_frames", self.val_max_frames, ge=1, none_ok=True)
        check_range("val_batch_size", self.val_batch_size, ge=1, le=MAX_BATCH_SIZE)
        check_range("val_solver_iterations", self.val_solver_iterations, ge=1,
                    le=MAX_ITERATIONS, none_ok=True)  # fmt: skip
        check_range("checkpoint_every", self.checkpoint_every, ge=1)


def load_train_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()
) -> TrainConfig:
    """``TrainConfig`` from a YAML file and ``key=value`` overrides (strict keys)."""
    return load_config(TrainConfig, path, overrides)


def split_dataset_config(data: DataConfig, split: str, train: bool) -> dict[str, Any]:
    """The dataset config dict of one split (``make_dataset(data.dataset, ...)``)."""
    sample = data.sample if train else data.validation_sample()
    d: dict[str, Any] = {"root": data.root, "split": split, "sample": sample}
    if data.layout is not None:
        d["layout"] = data.layout
    d = deep_merge(d, dict(data.options))
    if train:
        d = deep_merge(d, dict(data.train_options))
    return d


VALIDATION_KEYS = (
    "data.val_split", "data.val_crop_jitter_m", "data.val_sample", "val_max_frames",
    "best_metric", "model.norm_stats", "val_solver_iterations",
)  # fmt: skip
"""Dotted keys that define the validation score: a resumed run that changes one of them
(``--force``) scores ``best.pt`` again before comparing new scores with it."""


__all__ = [
    "VALIDATION_KEYS",
    "DataConfig",
    "OptimConfig",
    "TrainConfig",
    "load_train_config",
    "split_dataset_config",
]
