#!/usr/bin/env python
"""Benchmark GaFE (the SIBCL feature extractor) per frame: both views, batch 1.

Default input sizes (the project's defaults for SIBCL training and evaluation):

* ground image: KITTI's 1242 x 375 resized to **624 x 192** (``SampleConfig.image_size``;
  ~0.5x, both sides multiples of 16 so GaFE needs no padding);
* satellite: a **512 x 512** crop (``SampleConfig.sat_size_px``, ~100 m at 0.196 m/px).

For each encoder (``light`` = the default model, ``vgg16``, ``vgg19``) it reports, in JSON:
``forward_ms`` (eval mode, no autograd: ground + satellite forward, the median over
``--repeats`` after one warm-up), ``forward_backward_ms`` (train mode, forward of both views and
backward of a scalar of all outputs), ``parameters`` (one shared GaFE), and the peak memory of
each phase: ``peak_rss_mb`` (the measuring process' peak resident memory) and
``peak_extra_mb`` (its growth over the RSS before the first input was built). Each
encoder and phase runs in its own subprocess so that peaks do not mix. ``--threads`` (default
2) sets ``torch.set_num_threads``; the goal is ``forward_ms <= 400`` for the default model on
2 cores.

    python scripts/bench_gafe.py [--encoders light vgg16 vgg19] [--threads 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

GROUND_WH = (624, 192)  # px: KITTI 1242 x 375 resized
SAT_PX = 512  # px: satellite crop side
GOAL_MS = 400.0  # ms a frame for the default (light) model on 2 cores


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run_single(
    encoder: str, phase: str, threads: int, repeats: int, gw: int, gh: int, s: int
) -> dict:
    import torch

    from sibcl_fg.models.gafe import GaFE

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = GaFE(encoder)
    n_params = sum(p.numel() for p in model.parameters())
    base = _rss_mb()
    ground = torch.rand(1, 3, gh, gw)
    sat = torch.rand(1, 3, s, s)

    def fwd() -> list:
        return model(ground) + model(sat)

    times = []
    if phase == "forward":
        model.eval()
        with torch.inference_mode():
            for i in range(repeats + 1):
                t = time.perf_counter()
                fwd()
                if i:
                    times.append((time.perf_counter() - t) * 1e3)
    else:
        model.train()
        for i in range(repeats + 1):
            model.zero_grad(set_to_none=True)
            t = time.perf_counter()
            out = fwd()
            loss = sum(f.mean() + a.mean() for f, a in out)
            loss.backward()
            if i:
                times.append((time.perf_counter() - t) * 1e3)
            del out, loss
    peak = _rss_mb()
    return {
        "ms": statistics.median(times),
        "ms_all": [round(t, 1) for t in times],
        "parameters": n_params,
        "peak_rss_mb": round(peak, 1),
        "peak_extra_mb": round(peak - base, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--encoders", nargs="+", default=["light", "vgg16", "vgg19"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs (forward)")
    ap.add_argument("--repeats-backward", type=int, default=2, help="timed runs (fwd+bwd)")
    ap.add_argument("--ground", type=int, nargs=2, default=list(GROUND_WH), metavar=("W", "H"))
    ap.add_argument("--sat", type=int, default=SAT_PX)
    ap.add_argument("--no-backward", action="store_true", help="skip forward+backward")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--single", nargs=2, metavar=("ENCODER", "PHASE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    gw, gh = args.ground

    if args.single:
        enc, phase = args.single
        reps = args.repeats if phase == "forward" else args.repeats_backward
        res = run_single(enc, phase, args.threads, reps, gw, gh, args.sat)
        print(json.dumps(res))
        return 0

    import torch

    results: dict = {
        "ground_wh": [gw, gh],
        "sat_px": args.sat,
        "batch": 1,
        "threads": args.threads,
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "goal_forward_ms_light": GOAL_MS,
        "encoders": {},
    }
    phases = ["forward"] + ([] if args.no_backward else ["forward_backward"])
    for enc in args.encoders:
        entry: dict = {}
        for phase in phases:
            cmd = [
                sys.executable, __file__, "--single", enc, phase,
                "--threads", str(args.threads), "--repeats", str(args.repeats),
                "--repeats-backward", str(args.repeats_backward),
                "--ground", str(gw), str(gh), "--sat", str(args.sat),
            ]  # fmt: skip
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            res = json.loads(out.strip().splitlines()[-1])
            entry["parameters"] = res["parameters"]
            entry[f"{phase}_ms"] = round(res["ms"], 1)
            entry[f"{phase}_ms_all"] = res["ms_all"]
            entry[f"{phase}_peak_rss_mb"] = res["peak_rss_mb"]
            entry[f"{phase}_peak_extra_mb"] = res["peak_extra_mb"]
            print(f"{enc:6s} {phase:17s} {res['ms']:8.1f} ms", file=sys.stderr)
        results["encoders"][enc] = entry
    if "light" in results["encoders"]:
        results["light_meets_goal"] = results["encoders"]["light"]["forward_ms"] <= GOAL_MS
    results["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
