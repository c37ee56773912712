"""sibcl_fg.data: datasets behind one typed sample (see the module docstrings).

* :class:`Sample`, :func:`collate_samples` (``sample``); :func:`build_sample`,
  :class:`SampleConfig` (``build``); prior sampling (``sampling``).
* Satellite maps (``satmap``): :class:`XyzTileMap`, :class:`PatchMap`, :class:`GridTileMap`.
* KITTI (``kitti``): :class:`KittiRawDrive`, :class:`KittiCVLDataset` (three satellite
  layouts), :class:`KittiSequence` for sequential processing; Ford (``ford``):
  :class:`FordCVLDataset`.
* :data:`DATASETS`, :func:`make_dataset`, :func:`make_loader` (``registry``); training
  augmentations (``augment``).

Names are imported from their submodules on first access, so that importing a light
submodule (``sibcl_fg.data.calib``) does not import every dataset.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "sample": ("Sample", "collate_samples"),
    "oxts": ("DataError",),
    "build": ("SampleConfig", "build_sample"),
    "sampling": ("InitPoseConfig", "sample_init_offset", "split_offsets_to_init"),
    "satmap": (
        "GridTileMap",
        "PatchMap",
        "SatCrop",
        "SatelliteCoverageError",
        "SatelliteMap",
        "XyzTileMap",
    ),
    "kitti": (
        "KittiCVLConfig",
        "KittiCVLDataset",
        "KittiRawDrive",
        "KittiSequence",
        "SequenceFrame",
    ),
    "ford": ("FordCVLConfig", "FordCVLDataset"),
    "augment": ("AugmentConfig", "Augmentation", "PhotometricConfig"),
    "registry": ("DATASETS", "make_dataset", "make_loader", "set_epoch"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'sibcl_fg.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"sibcl_fg.data.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
