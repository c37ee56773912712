"""Benchmark of the DataLoader path: samples per second of KITTI-CVL batches (prints JSON).

Default sizes (``SampleConfig()``): the native 1242 x 375 image, 5000 LiDAR points, a 512 px
satellite crop; batch 3 (paper); 2 worker processes pinned to the first ``--cores`` CPUs (2).
Each layout given is timed over ``--batches`` batches after one warm-up batch (worker start
and first tile decodes), the dataset cycled when it is shorter. For ``grid`` on a synthetic
world without ``satmap_18/`` the world's satellite is first written as SIBCL grid tiles.

Usage: `python scripts/bench_dataloader.py [--data WORLD] [--layout patches tiles grid]
[--split train] [--batch-size 3] [--workers 2] [--batches 20]`. Without ``--data`` a small
synthetic world is generated first (``sibcl-fg synth --town suburb --seed 11 --drives 2
--frames 12 --size 160 --margin 60``, ~30 s on 2 cores) in a temporary folder.
Goal (issue 4, 2 CPU cores): >= 10 samples/s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (the finished workers)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


def _pin(cores: int) -> list[int]:
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return []
    keep = cpus[: max(int(cores), 1)]
    os.sched_setaffinity(0, keep)
    return keep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="a KITTI-CVL / synthetic world root")
    ap.add_argument("--layout", nargs="+", default=["patches", "tiles", "grid"],
                    choices=["patches", "tiles", "grid"])  # fmt: skip
    ap.add_argument("--split", default="train")
    ap.add_argument("--batch-size", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cores", type=int, default=2, help="CPUs the benchmark may use")
    ap.add_argument("--batches", type=int, default=20, help="timed batches per layout")
    ap.add_argument("--augment", action="store_true", help="with the training augmentations")
    args = ap.parse_args()

    cpus = _pin(args.cores)
    res: dict = {"cpu_count": os.cpu_count(), "cpus_used": len(cpus) or os.cpu_count()}
    import torch

    torch.set_num_threads(max(1, args.cores))
    from torch.utils.data import Dataset

    from sibcl_fg.data.augment import AugmentConfig
    from sibcl_fg.data.build import SampleConfig
    from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
    from sibcl_fg.data.registry import make_loader

    tmp = grid_tmp = None
    root = args.data
    if root is None:
        from sibcl_fg.synth.export import synthesize

        tmp = tempfile.TemporaryDirectory(prefix="bench_dataloader_")
        root = Path(tmp.name) / "world"
        t = time.perf_counter()
        synthesize(root, style="suburb", seed=11, n_drives=2, frames=12, size_m=160.0,
                   margin_m=60.0)  # fmt: skip
        res["world_generated_s"] = round(time.perf_counter() - t, 1)
    res["data"] = str(root)

    class Cycle(Dataset):
        """``n`` items cycling over a dataset (so that short worlds still fill the timing)."""

        def __init__(self, ds: Dataset, n: int) -> None:
            self.ds, self.n = ds, n

        def __len__(self) -> int:
            return self.n

        def __getitem__(self, i: int):
            return self.ds[i % len(self.ds)]

    sample = SampleConfig()
    res.update(
        {
            "split": args.split,
            "batch_size": args.batch_size,
            "workers": args.workers,
            "image_size": sample.image_size or "native",
            "n_points": sample.n_points,
            "sat_size_px": sample.sat_size_px,
            "augment": bool(args.augment),
            "layouts": {},
        }
    )
    for layout in args.layout:
        layout_root = root
        if layout == "grid" and not (root / "satmap_18").is_dir():
            # a synthetic world: write its satellite as SIBCL grid tiles next to it
            from sibcl_fg.synth.sibcl_layout import write_sibcl_grid

            if grid_tmp is None:
                grid_tmp = tempfile.TemporaryDirectory(prefix="bench_dataloader_grid_")
                write_sibcl_grid(root, Path(grid_tmp.name), link_raw_from=root)
            layout_root = Path(grid_tmp.name)
        cfg = KittiCVLConfig(root=layout_root, split=args.split, layout=layout, sample=sample,
                             augment=AugmentConfig() if args.augment else None)  # fmt: skip
        ds = KittiCVLDataset(cfg)
        n_items = args.batch_size * (args.batches + 1)
        loader = make_loader(Cycle(ds, n_items), batch_size=args.batch_size, shuffle=False,
                             num_workers=args.workers, seed=0)  # fmt: skip
        load0 = os.getloadavg()[0]
        cpu0 = _cpu_s()
        t_start = time.perf_counter()
        it = iter(loader)
        first = next(it)  # warm-up: worker start, first decodes
        t0 = time.perf_counter()
        n = 0
        for batch in it:
            n += len(batch.ids["key"])
        dt = time.perf_counter() - t0
        del it  # the workers exit and are reaped: their CPU time is counted
        cpu = _cpu_s() - cpu0
        n_all = n + len(first.ids["key"])
        res["layouts"][layout] = {
            "frames_in_split": len(ds),
            "timed_samples": n,
            "seconds": round(dt, 3),
            "samples_per_s": round(n / dt, 2),
            "first_batch_s": round(t0 - t_start, 3),
            # CPU seconds a sample costs (workers + main, worker start included) and the rate
            # that allows on the cores used when nothing else runs on them
            "cpu_s_per_sample": round(cpu / n_all, 4),
            "cpu_bound_samples_per_s": round(res["cpus_used"] * n_all / cpu, 2),
            "load_average_at_start": round(load0, 2),
            "batch_shapes": {
                "image": "x".join(map(str, first.image.shape)),
                "satellite": "x".join(map(str, first.satellite.shape)),
                "points_cam": "x".join(map(str, first.points_cam.shape)),
            },
        }
    rates = [v["samples_per_s"] for v in res["layouts"].values()]
    res["min_samples_per_s"] = min(rates)
    res["goal_samples_per_s"] = 10.0
    res["meets_goal"] = min(rates) >= 10.0
    print(json.dumps(res, indent=2))
    for t in (tmp, grid_tmp):
        if t is not None:
            t.cleanup()


if __name__ == "__main__":
    main()
