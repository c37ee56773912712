"""The DataLoader path (workers, seeding, DistributedSampler) and the dataset registry."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler

from sibcl_fg.config import ConfigError
from sibcl_fg.data.augment import AugmentConfig
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.ford import FordCVLConfig, FordCVLDataset
from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
from sibcl_fg.data.registry import DATASETS, make_dataset, make_loader, set_epoch
from sibcl_fg.data.sample import Sample

SMALL = {"image_size": [310, 94], "n_points": 256, "sat_size_px": 128}


def small_cfg(root, split="test2", **kw) -> KittiCVLConfig:
    sample = SampleConfig(image_size=(310, 94), n_points=256, sat_size_px=128)
    return KittiCVLConfig(root=root, split=split, layout="tiles", sample=sample, **kw)


def keys(loader) -> list[str]:
    return [k for batch in loader for k in batch.ids["key"]]


class Cached(Dataset):
    """The samples of a dataset read once (the sampler tests need many passes)."""

    def __init__(self, ds: KittiCVLDataset) -> None:
        self.samples = [ds[i] for i in range(len(ds))]
        self.frames = ds.frames

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]


@pytest.fixture(scope="module")
def cached(synth_root) -> Cached:
    return Cached(KittiCVLDataset(small_cfg(synth_root)))


def test_registry_has_both_datasets_and_builds_from_dicts(synth_root):
    assert DATASETS == {"kitti": KittiCVLDataset, "ford": FordCVLDataset}
    assert KittiCVLDataset.config_class is KittiCVLConfig
    assert FordCVLDataset.config_class is FordCVLConfig
    ds = make_dataset("kitti", {"root": str(synth_root), "split": "test1", "layout": "tiles",
                                "sample": SMALL})  # fmt: skip
    assert isinstance(ds, KittiCVLDataset) and ds.cfg.sample.image_size == (310, 94)
    assert len(make_dataset("kitti", small_cfg(synth_root))) == 10
    with pytest.raises(ConfigError, match=r"unknown dataset 'kitty'; known datasets: "
                                          r"\['ford', 'kitti'\]"):  # fmt: skip
        make_dataset("kitty", {})
    with pytest.raises(ConfigError, match=r"dataset 'kitti': unknown config key.*'splitt'"):
        make_dataset("kitti", {"root": str(synth_root), "splitt": "test1"})
    with pytest.raises(ConfigError, match=r"layout: expected one of \['patches', 'grid'"):
        make_dataset("kitti", {"root": str(synth_root), "layout": "mosaic"})
    with pytest.raises(ConfigError, match="expected a KittiCVLConfig or a mapping"):
        make_dataset("kitti", FordCVLConfig())


def test_loader_batches_with_and_without_workers(synth_root):
    ds = KittiCVLDataset(small_cfg(synth_root))
    plain = make_loader(ds, batch_size=4, shuffle=False, num_workers=0)
    batches = list(plain)
    assert [len(b.ids["key"]) for b in batches] == [4, 4, 2]
    b = batches[0]
    assert isinstance(b, Sample)
    assert b.image.shape == (4, 3, 94, 310) and b.satellite.shape == (4, 3, 128, 128)
    assert b.points_cam.shape == (4, 256, 3) and b.points_mask.shape == (4, 256)
    assert b.pose_gt.data.shape == (4, 3) and b.camera.data.shape == (4, 6)
    assert b.sat_proj.data.shape == (4, 5) and b.timestamp.dtype == torch.float64
    assert keys(plain) == [f.key for f in ds.frames]
    workers = make_loader(ds, batch_size=4, shuffle=False, num_workers=2)
    wb = list(workers)
    assert keys(workers) == keys(plain)
    for x, y in zip(batches, wb, strict=True):
        torch.testing.assert_close(x.image, y.image)
        torch.testing.assert_close(x.points_cam, y.points_cam)
        torch.testing.assert_close(x.pose_init.data, y.pose_init.data)


def test_shuffle_is_seeded(cached):
    ds = cached
    a = keys(make_loader(ds, batch_size=3, shuffle=True, seed=7))
    b = keys(make_loader(ds, batch_size=3, shuffle=True, seed=7))
    c = keys(make_loader(ds, batch_size=3, shuffle=True, seed=8))
    assert a == b and a != c and sorted(a) == sorted(f.key for f in ds.frames)
    assert a != [f.key for f in ds.frames]


def test_augmented_batches_reproducible_and_changing_per_epoch(synth_root):
    ds = KittiCVLDataset(small_cfg(synth_root, augment=AugmentConfig(seed=2)))
    loader = make_loader(ds, batch_size=5, num_workers=2, seed=1)
    e0 = next(iter(loader))
    again = next(iter(make_loader(ds, batch_size=5, num_workers=0, seed=1)))
    torch.testing.assert_close(e0.image, again.image)
    torch.testing.assert_close(e0.pose_gt.data, again.pose_gt.data)
    set_epoch(loader, 1)
    assert ds.epoch == 1
    e1 = next(iter(loader))  # the workers start again and see the new epoch
    assert not torch.equal(e1.image, e0.image)
    assert e1.ids["sat_rotation_rad"] != e0.ids["sat_rotation_rad"]


def test_distributed_sampler_shards_the_dataset(cached, tmp_path):
    ds = cached
    shards = []
    for rank in (0, 1):
        loader = make_loader(ds, batch_size=2, shuffle=True, seed=3, distributed=True,
                             num_replicas=2, rank=rank)  # fmt: skip
        assert isinstance(loader.sampler, DistributedSampler)
        shards.append(keys(loader))
    assert len(shards[0]) == len(shards[1]) == 5
    assert not set(shards[0]) & set(shards[1])
    assert set(shards[0]) | set(shards[1]) == {f.key for f in ds.frames}
    # reshuffled by set_epoch, with the same order on every rank
    loader = make_loader(ds, batch_size=2, shuffle=True, seed=3, distributed=True,
                         num_replicas=2, rank=0)  # fmt: skip
    set_epoch(loader, 4)
    assert keys(loader) != shards[0]
    # under an initialised process group (as torchrun does) rank and size come from it
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0,
                            world_size=1)  # fmt: skip
    try:
        loader = make_loader(ds, batch_size=4, shuffle=False, distributed=True)
        assert loader.sampler.num_replicas == 1 and keys(loader) == [f.key for f in ds.frames]
    finally:
        dist.destroy_process_group()


def test_bad_loader_arguments(cached):
    ds = cached
    with pytest.raises(ConfigError, match="batch_size"):
        make_loader(ds, batch_size=0)
    with pytest.raises(ConfigError, match="num_workers"):
        make_loader(ds, batch_size=1, num_workers=-1)
