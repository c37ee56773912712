"""Training throughput: samples per CPU-hour and where a step's time goes; print JSON.

    python scripts/bench_train.py --data ROOT [--split FILE] [--configs bundled,campaign]
        [--steps 3] [--threads 2] [--out FILE]

For each configuration (``bundled``: the training config of the bundled model,
``sibcl_fg/assets/sibcl_default.yaml``: 624 x 192 px images, 384 px crops, 2000 points, LM on
3 levels; ``campaign``: ``configs/campaign.yaml``: search + LM on 2 levels at 416 x 128 px,
256 px crops, 1000 points; ``campaign_full_size``: the campaign at the bundled sizes; or a path
to a YAML training config) the script builds
the model and ``--steps`` batches of the config's batch size from ROOT's split (training-time
sampling: crop jitter and augmentation as configured), runs one warm-up step, then times
forward (GaFE, search, LM), loss and backward + Adam step, in wall clock and in process CPU
seconds. ``samples_per_cpu_hour`` = batch size / CPU seconds per step x 3600 (CPU time, so a
loaded machine inflates it less than wall clock; both are reported).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from sibcl_fg.data.registry import make_dataset
from sibcl_fg.data.sample import collate_samples
from sibcl_fg.train import load_train_config, split_dataset_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "bundled": (ROOT / "sibcl_fg" / "assets" / "sibcl_default.yaml", []),
    "campaign": (ROOT / "configs" / "campaign.yaml", []),
    "campaign_full_size": (
        ROOT / "configs" / "campaign.yaml",
        ["data.sample.image_size=[624,192]", "data.sample.sat_size_px=384",
         "data.sample.n_points=2000"],
    ),
}  # fmt: skip


def _cpu() -> float:
    return time.process_time()


def bench(name: str, path: Path, overrides: list[str], data: Path, split: str, steps: int) -> dict:
    from sibcl_fg.models import SIBCLModel

    cfg = load_train_config(path, [*overrides, f"data.root={data}", f"data.train_split={split}"])
    ds = make_dataset(cfg.data.dataset, split_dataset_config(cfg.data, cfg.data.train_split, True))
    torch.manual_seed(0)
    model = SIBCLModel(cfg.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    B = int(cfg.batch_size)
    n = len(ds)
    batches = [collate_samples([ds[(7 * (i * B + j)) % n] for j in range(B)])
               for i in range(steps + 1)]  # fmt: skip
    rec: dict[str, list[float]] = {k: [] for k in
                                   ("fwd_wall", "gafe", "search", "lm", "loss_wall",
                                    "bwd_wall", "step_wall", "step_cpu")}  # fmt: skip
    for i, batch in enumerate(batches):
        c0, t0 = _cpu(), time.perf_counter()
        pred = model(batch)
        t1 = time.perf_counter()
        loss = model.loss(batch, pred)["total"]
        t2 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        opt.step()
        t3, c3 = time.perf_counter(), _cpu()
        if i == 0:
            continue  # warm-up
        tm = pred["timing"]
        for k, v in (("fwd_wall", t1 - t0), ("gafe", tm["gafe_ms"] / 1e3),
                     ("search", tm["search_ms"] / 1e3), ("lm", tm["lm_ms"] / 1e3),
                     ("loss_wall", t2 - t1), ("bwd_wall", t3 - t2), ("step_wall", t3 - t0),
                     ("step_cpu", c3 - c0)):  # fmt: skip
            rec[k].append(v)
    mean = {k: sum(v) / len(v) for k, v in rec.items()}
    return {
        "config": str(path),
        "overrides": overrides,
        "batch_size": B,
        "mode": cfg.model.mode,
        "image_size": list(cfg.data.sample.image_size or []),
        "sat_size_px": cfg.data.sample.sat_size_px,
        "n_points": cfg.data.sample.n_points,
        "lm_iterations": cfg.model.solver.iterations,
        "seconds_per_step": {k: round(v, 3) for k, v in mean.items()},
        "samples_per_cpu_hour": round(B / mean["step_cpu"] * 3600.0, 1),
        "samples_per_wall_hour": round(B / mean["step_wall"] * 3600.0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--configs", default="bundled,campaign,campaign_full_size")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    out: dict[str, Any] = {"threads": a.threads, "steps": a.steps, "results": {}}
    for name in a.configs.split(","):
        path, ov = CONFIGS.get(name, (Path(name), []))
        out["results"][name] = bench(name, path, ov, a.data, a.split, a.steps)
    base = out["results"].get("bundled")
    if base:
        for r in out["results"].values():
            r["speedup_vs_bundled"] = round(r["samples_per_cpu_hour"]
                                            / base["samples_per_cpu_hour"], 2)  # fmt: skip
    text = json.dumps(out, indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
