"""Time the batched LM pose solver (sibcl_fg.solver.LMSolver) on CPU; print JSON.

    python scripts/bench_solver.py [--threads 2] [--points 5000] [--iterations 20]
        [--batches 1,8] [--repeats 7] [--naive-repeats 2] [--out FILE]

The issue-5 setting: 5000 points, 3 levels x 20 iterations, channels 128/128/32 on feature
maps 32x32 / 128x128 / 512x512 (a 512 px satellite crop at 0.2 m/px, strides 16/4/1),
channels-last maps as GaFE delivers them, float32, ``torch.inference_mode``. The features are
an analytic multi-frequency field (no network), initial poses 5 m / 20 deg off the truth.

Configurations, each in a fresh subprocess so that its peak memory is its own:

* ``fast``: ``LMSolver`` with early stop off (all 60 iterations run);
* ``fast_early_stop``: the same in eval mode with ``cfg.early_stop`` (the test-time default);
* ``naive``: the textbook formulation with the same LM loop: per iteration the residuals and
  the materialised Jacobian ``J`` (B, N, C, 3) from ``residuals`` and ``H = J^T W J``,
  ``g = J^T W r`` from ``build_system`` (no per-point cache, no factoring).

Per configuration and batch size: milliseconds per frame (median and min over the repeats,
wall clock and process CPU time), the peak resident memory of the process (``ru_maxrss``) and
its growth over the inputs alone, the final errors, and the iterations run per level.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

import torch

from sibcl_fg.solver import (
    LMSolver,
    SolverConfig,
    build_system,
    lm_step,
    residuals,
)
from sibcl_fg.solver.analytic import make_scene


def naive_solve(solver: LMSolver, sc: dict) -> torch.Tensor:
    """The same coarse-to-fine LM loop on the plain formulation (materialised J)."""
    cfg = solver.cfg
    lams = solver.lambdas()
    pose = sc["pose_init"]
    for li, level in enumerate(sc["levels"]):
        for _ in range(cfg.iterations):
            r, J, w, valid = residuals(level, sc["points"], pose, sc["proj"], sc["S"])
            H, g, _ = build_system(r, J.materialize(), w, cfg.robust, cfg.robust_scale)
            delta, ok = lm_step(H, g, lams[li])
            ok = ok & (valid.sum(-1) >= cfg.min_points)
            pose = pose + delta * ok[:, None].to(pose.dtype)
    return pose


def _status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's resident-memory high-water mark (Linux >= 4.0); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def run_child(args: argparse.Namespace) -> dict:
    """One configuration (mode, batch, threads), in its own process."""
    torch.set_num_threads(args.threads)
    sc = make_scene(args.batch, args.points)
    inputs_mb = (
        sum(
            t.numel() * t.element_size()
            for lv in sc["levels"]
            for t in (lv.F_sat, lv.A_sat, lv.f_grd, lv.a_grd)
        )
        / 2**20
    )
    rss_before = _status_kb("VmRSS")
    hwm_reset = _reset_peak_rss()
    early = args.mode == "fast_early_stop"
    solver = LMSolver(SolverConfig(iterations=args.iterations, early_stop=early), 3).eval()
    repeats = args.naive_repeats if args.mode == "naive" else args.repeats
    walls, cpus, result = [], [], None
    with torch.inference_mode():
        for i in range(repeats + 1):  # the first run warms up
            t0, c0 = time.perf_counter(), time.process_time()
            if args.mode == "naive":
                pose = naive_solve(solver, sc)
                iters = [args.iterations] * 3
            else:
                result = solver(
                    sc["points"], sc["mask"], sc["proj"], sc["S"], sc["pose_init"], sc["levels"]
                )
                pose, iters = result.pose, result.iterations
            if i:
                walls.append((time.perf_counter() - t0) * 1e3 / args.batch)
                cpus.append((time.process_time() - c0) * 1e3 / args.batch)
    err = pose.double() - sc["pose_gt"].double()
    hwm = _status_kb("VmHWM")
    if hwm_reset and rss_before is not None and hwm is not None:
        memory = {
            "method": "VmHWM, reset (/proc/self/clear_refs) once the inputs existed",
            "peak_rss_mb": round(hwm / 1024, 1),
            "peak_over_inputs_mb": round((hwm - rss_before) / 1024, 1),
        }
    else:
        memory = {
            "method": "ru_maxrss (includes building the inputs)",
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        }
    memory["feature_inputs_mb"] = round(inputs_mb, 1)
    walls.sort()
    cpus.sort()
    return {
        "mode": args.mode,
        "batch": args.batch,
        "threads": args.threads,
        "ms_per_frame": {
            "median": round(walls[len(walls) // 2], 2),
            "min": round(walls[0], 2),
            "cpu_median": round(cpus[len(cpus) // 2], 2),
        },
        "repeats": repeats,
        "iterations_per_level": iters,
        "memory": memory,
        "max_error": {
            "xy_m": float(err[:, :2].norm(dim=-1).max()),
            "yaw_deg": float(err[:, 2].abs().max() * 180 / math.pi),
        },
        "failed": int(result.failed.sum()) if result is not None else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", default="2,1", help="torch threads, a list (default: 2,1)")
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--naive-repeats", type=int, default=2)
    ap.add_argument("--modes", default="fast,fast_early_stop,naive")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--mode", help=argparse.SUPPRESS)  # child process: one configuration
    ap.add_argument("--batch", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mode:
        args.threads = int(args.threads)
        print(json.dumps(run_child(args)))
        return

    threads = [int(x) for x in str(args.threads).split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    load_before = [round(x, 2) for x in os.getloadavg()]
    runs = []
    for nt in threads:
        for mode in args.modes.split(","):
            for b in batches:
                cmd = [sys.executable, __file__, "--mode", mode, "--batch", str(b)]
                cmd += ["--threads", str(nt), "--points", str(args.points)]
                cmd += ["--iterations", str(args.iterations), "--repeats", str(args.repeats)]
                cmd += ["--naive-repeats", str(args.naive_repeats)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if out.returncode:
                    runs.append(
                        {"mode": mode, "batch": b, "threads": nt, "error": out.stderr[-2000:]}
                    )
                else:
                    runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
                got = runs[-1].get("ms_per_frame")
                print(f"[bench_solver] {nt} threads, {mode}, batch {b}: {got}", file=sys.stderr)

    def ms(mode: str, b: int, nt: int) -> float | None:
        for r in runs:
            if (r["mode"], r["batch"], r["threads"]) == (mode, b, nt) and "ms_per_frame" in r:
                return r["ms_per_frame"]["median"]
        return None

    summary = {}
    for nt in threads:
        for b in batches:
            f, e, n = ms("fast", b, nt), ms("fast_early_stop", b, nt), ms("naive", b, nt)
            summary[f"threads_{nt}_batch_{b}"] = {
                "fast_ms": f,
                "fast_early_stop_ms": e,
                "naive_ms": n,
                "naive_over_fast": round(n / f, 1) if f and n else None,
            }
    report = {
        "benchmark": "sibcl_fg.solver.LMSolver on CPU, ms per frame",
        "setting": {
            "points": args.points,
            "levels": f"3 x {args.iterations} iterations",
            "channels": [128, 128, 32],
            "feature_maps": ["32x32", "128x128", "512x512"],
            "satellite_crop_px": 512,
            "dtype": "float32",
            "threads": threads,
            "init_offset": "5 m / 20 deg",
            "mode_fast": "early stop off: all 60 iterations",
        },
        "goal_ms_per_frame": 30,
        "summary": summary,
        "runs": runs,
        "machine": {
            "cpu_count": os.cpu_count(),
            "loadavg_1_5_15_before": load_before,
            "loadavg_1_5_15_after": [round(x, 2) for x in os.getloadavg()],
            "python": platform.python_version(),
            "torch": torch.__version__,
            "processor": platform.processor() or platform.machine(),
        },
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
