"""Time `generate_town` for full-size towns of each style; prints JSON {style: seconds, ...}.

Usage: python scripts/bench_town.py [--size 500] [--seed 0] [--threads 2]
Goal (issue 3): < 20 s per 500 m town (0.1 m ground raster over the 800 m extent) on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=float, default=500.0, help="m, side of the town core")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="cv2 / BLAS threads (cores)")
    ap.add_argument("--styles", default="downtown,suburb,rural")
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(args.threads))
    import cv2

    from sibcl_fg.synth.town import generate_town, town_summary
    from sibcl_fg.synth.world import TownConfig

    cv2.setNumThreads(args.threads)
    out: dict[str, object] = {}
    counts: dict[str, dict] = {}
    for style in args.styles.split(","):
        t0 = time.perf_counter()
        town = generate_town(TownConfig(style=style, seed=args.seed, size_m=args.size))
        out[style] = round(time.perf_counter() - t0, 3)
        s = town_summary(town)
        s.pop("class_fraction")
        counts[style] = s
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out["size_m"] = args.size
    out["towns"] = counts
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
