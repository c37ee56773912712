"""Time the exhaustive pose search and search + LM on CPU; print JSON.

    python scripts/bench_search.py [--threads 1] [--points 5000] [--frames 8] [--repeats 5]
        [--search-points 1024] [--out FILE]

The default test-time setting: a 512 px crop (0.2 m/px), levels 32x32 / 128x128 / 512x512 with
128 / 128 / 32 channels (the analytic plane-wave scene of ``sibcl_fg.solver.analytic``, no
network), 5000 points, priors 8 m / 25 deg off the truth, the search window +-10 m / +-30 deg
(2.5 deg yaw bins, 1.6 m lattice), 20 LM iterations a level with the test-time early stop.

Configurations, per frame (one frame at a time, ``--frames`` of them, best of ``--repeats``):
``search`` (the search alone), ``search_lm`` (search, then the LM on levels 1-2 from its best
pose), ``lm`` (the paper's mode: LM from the prior on the three levels, early stop) and
``lm_full`` (the same, all 60 iterations). With the errors of each on the analytic scene.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import torch

from sibcl_fg.geometry.map_pose import position_error, yaw_error
from sibcl_fg.solver import LMSolver, SolverConfig
from sibcl_fg.solver.analytic import make_scene
from sibcl_fg.solver.search import SearchConfig, pose_search


def _errors(pose: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    pose, gt = pose.double(), gt.double()
    pos = position_error(pose, gt)
    yaw = torch.rad2deg(yaw_error(pose, gt)).abs()
    return {"position_median_m": float(pos.median()), "position_max_m": float(pos.max()),
            "yaw_median_deg": float(yaw.median())}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--search-points", type=int, default=1024)
    ap.add_argument("--out")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    scene = make_scene(a.frames, a.points, offset=(8.0, 25.0))
    cfg = SearchConfig(n_points=a.search_points)
    lm = LMSolver(SolverConfig(iterations=20), n_levels=3).eval()
    lm_full = LMSolver(SolverConfig(iterations=20, early_stop=False), n_levels=3).eval()

    def frame(i: int) -> dict:
        lv = [type(x)(*(getattr(x, f)[i : i + 1] for f in x.__dataclass_fields__))
              for x in scene["levels"]]  # fmt: skip
        proj = type(scene["proj"])(scene["proj"].data[i : i + 1])
        return {"levels": lv, "points": scene["points"][i : i + 1],
                "mask": scene["mask"][i : i + 1], "proj": proj,
                "init": scene["pose_init"][i : i + 1]}  # fmt: skip

    frames = [frame(i) for i in range(a.frames)]

    def run_search(f: dict):
        lv = f["levels"][0]
        return pose_search(lv.F_sat, lv.A_sat, lv.f_grd, lv.a_grd, lv.grd_valid, f["points"],
                           f["mask"], f["init"], f["proj"], scene["S"], cfg, 0.02)  # fmt: skip

    def run_search_lm(f: dict):
        res = run_search(f)
        return lm(f["points"], f["mask"], f["proj"], scene["S"], res.poses[:, 0], f["levels"], 1)

    def run_lm(solver: LMSolver):
        return lambda f: solver(f["points"], f["mask"], f["proj"], scene["S"], f["init"],
                                f["levels"])  # fmt: skip

    configs = {"search": run_search, "search_lm": run_search_lm, "lm": run_lm(lm),
               "lm_full": run_lm(lm_full)}  # fmt: skip
    out: dict = {"threads": a.threads, "points": a.points, "frames": a.frames,
                 "search": {"n_points": cfg.n_points, "window_m": cfg.window_m,
                            "window_yaw_deg": cfg.window_yaw_deg,
                            "yaw_step_deg": cfg.yaw_step_deg, "upsample": cfg.upsample},
                 "machine": platform.processor() or platform.machine(), "results": {}}  # fmt: skip
    with torch.inference_mode():
        for name, fn in configs.items():
            per_frame, poses = [], []
            for f in frames:
                fn(f)  # warm-up
                best = math.inf
                for _ in range(a.repeats):
                    t0 = time.perf_counter()
                    r = fn(f)
                    best = min(best, time.perf_counter() - t0)
                per_frame.append(best * 1e3)
                poses.append(r.poses[:, 0] if hasattr(r, "poses") else r.pose)
            ms = torch.tensor(per_frame)
            out["results"][name] = {"ms_median": float(ms.median()), "ms_max": float(ms.max()),
                                    **_errors(torch.cat(poses), scene["pose_gt"])}  # fmt: skip
    text = json.dumps(out, indent=1)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
