"""Datasets by name (``DATASETS``, ``make_dataset``) and the torch DataLoader path.

``make_dataset("kitti", {...})`` builds the dataset's typed config from a dict (strict keys,
``ConfigError`` naming the dotted key) or takes a config object as is. ``make_loader`` batches
with :func:`collate_samples`, seeds its workers reproducibly and shards with a
``DistributedSampler`` under torchrun.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from sibcl_fg.config import ConfigError, from_dict
from sibcl_fg.data.ford import FordCVLConfig, FordCVLDataset
from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
from sibcl_fg.data.sample import collate_samples

DATASETS: dict[str, type] = {"kitti": KittiCVLDataset, "ford": FordCVLDataset}
"""Dataset classes by name: ``kitti`` (KITTI-CVL), ``ford`` (FordAV-CVL)."""


def config_class(dataset_cls: type) -> type:
    """The typed config of a dataset class (its ``config_class`` or ``<Name>Config``)."""
    cls = getattr(dataset_cls, "config_class", None)
    if cls is not None:
        return cls
    import importlib

    module = importlib.import_module(dataset_cls.__module__)
    name = dataset_cls.__name__.removesuffix("Dataset") + "Config"
    if not hasattr(module, name):
        raise ConfigError(f"{dataset_cls.__name__}: no config class {name} in {module.__name__}")
    return getattr(module, name)


def make_dataset(name: str, cfg: Any = None, **kwargs: Any) -> Dataset:
    """The dataset ``name`` built from a config object or a plain dict (YAML section)."""
    if name not in DATASETS:
        raise ConfigError(f"unknown dataset {name!r}; known datasets: {sorted(DATASETS)}")
    dataset_cls = DATASETS[name]
    cfg_cls = config_class(dataset_cls)
    if cfg is None or isinstance(cfg, Mapping):
        try:
            cfg = from_dict(cfg_cls, dict(cfg or {}))
        except (ConfigError, TypeError) as err:  # TypeError: a required field is missing
            raise ConfigError(f"dataset {name!r}: {err}") from err
    elif not isinstance(cfg, cfg_cls):
        raise ConfigError(
            f"dataset {name!r}: expected a {cfg_cls.__name__} or a mapping, got "
            f"{type(cfg).__name__}"
        )
    return dataset_cls(cfg, **kwargs)


# --------------------------------------------------------------------------- DataLoader
def seed_worker(worker_id: int) -> None:
    """``worker_init_fn``: numpy and ``random`` from the worker's torch seed (set by the loader)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)  # noqa: NPY002 - the legacy global RNG is what libraries draw from
    random.seed(seed)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool = False,
    num_workers: int = 0,
    seed: int = 0,
    distributed: bool = False,
    *,
    drop_last: bool = False,
    pin_memory: bool = False,
    num_replicas: int | None = None,
    rank: int | None = None,
    prefetch_factor: int | None = None,
    persistent_workers: bool = False,
) -> DataLoader:
    """A DataLoader of batched :class:`Sample` objects.

    ``seed`` fixes the shuffle order and the workers' seeds (worker ``k`` of epoch ``e`` gets
    torch seed ``base + k`` where ``base`` is drawn from the loader's generator). With
    ``distributed`` a ``DistributedSampler`` shards the dataset across processes (rank and world
    size from the initialised process group unless given) and shuffles with ``seed``; call
    :func:`set_epoch` at the start of every epoch so that shards reshuffle and augmentations
    change (workers are started per epoch and copy the dataset's epoch, unless
    ``persistent_workers``, which keeps them and their copy of the epoch).
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise ConfigError(f"num_workers must be >= 0, got {num_workers}")
    sampler = None
    if distributed:
        sampler = DistributedSampler(
            dataset,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
        )
    gen = torch.Generator().manual_seed(int(seed))
    extra: dict[str, Any] = {}
    if num_workers > 0:
        extra["persistent_workers"] = persistent_workers
        if prefetch_factor is not None:
            extra["prefetch_factor"] = prefetch_factor
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate_samples,
        worker_init_fn=seed_worker,
        generator=gen,
        drop_last=drop_last,
        pin_memory=pin_memory,
        **extra,
    )


def set_epoch(loader: DataLoader, epoch: int) -> None:
    """Tell the sampler (distributed reshuffle) and the dataset (augmentation seeds) the epoch."""
    sampler = getattr(loader, "sampler", None)
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)  # type: ignore[union-attr]
    dataset = loader.dataset
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)  # type: ignore[attr-defined]


__all__ = [
    "DATASETS",
    "config_class",
    "make_dataset",
    "make_loader",
    "seed_worker",
    "set_epoch",
    "FordCVLConfig",
    "KittiCVLConfig",
]
