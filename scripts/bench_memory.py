"""Peak memory of ``sibcl-fg smooth`` against drive length: is it flat once the drive crosses
more satellite windows than the feature cache holds? Prints (and writes) JSON.

    .venv/bin/python scripts/bench_memory.py [--world DIR] [--frames 100,400] [--cache 2]
        [--mode offline] [--checkpoint PT] [--out bench_memory.json] [key=value ...]

One generated drive (``sibcl-fg synth``, made in ``--world`` when that folder has no world:
one rural drive of the longest ``--frames``, a small town) is localized by ``sibcl-fg smooth``
as a subprocess for each frame count (``stop=N`` of the same drive), with the satellite
feature cache lowered to ``--cache`` windows (``sat_cache_windows``) of ``sat_window_px`` px on
a ``sat_window_step_px`` grid, so that the drive crosses many more windows than the cache holds
(``summary.json``'s ``sat_cache.windows_computed`` says how many were computed). The peak
resident memory of each run is the ``ru_maxrss`` that ``wait4`` returns for it (the process and
the children it waited for), checked against polling ``/proc`` (the process tree's summed RSS).
Goal: the longest run's peak within 10 % of the shortest's (``ratio`` <= 1.10).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent / "sibcl-fg"
SIZES = [
    "sample.image_size=[208,64]",
    "sample.n_points=300",
    "sample.sat_size_px=128",
    "sat_window_px=160",
    "sat_window_step_px=32",
    "model.solver.iterations=5",
    "progress=false",
    "calibration=",
]
"""Small inputs of every run: 160 px (~31 m) windows on a 32 px (~6 m) grid, so that even the
first 100 frames (~25 m from a standing start) cross more windows than the cache holds."""
GOAL_RATIO = 1.10


def _tree_rss_kb(pid: int) -> int:
    """Summed VmRSS (kB) of ``pid`` and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total


def run_measured(cmd: list[str], cwd: Path, log: Path) -> dict[str, Any]:
    """Run ``cmd``; its exit status, wall time, ``ru_maxrss`` (wait4) and polled peak RSS."""
    peak = [0]
    t0 = time.monotonic()
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=f, stderr=subprocess.STDOUT)
        done = threading.Event()

        def poll() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], _tree_rss_kb(proc.pid))
                done.wait(0.25)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        done.set()
        th.join()
    return {
        "rc": proc.returncode,
        "wall_s": round(time.monotonic() - t0, 1),
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),  # Linux: kB
        "peak_rss_polled_mb": round(peak[0] / 1024, 1),
    }


def first_drive(root: Path) -> str:
    raw = root / "raw_data"
    for date in sorted(p for p in raw.iterdir() if p.is_dir()):
        drives = sorted(p.name for p in date.iterdir() if p.is_dir() and "_drive_" in p.name)
        if drives:
            return drives[0]
    raise SystemExit(f"{raw}: no drive folder")


def make_world(world: Path, frames: int, size: float, margin: float, seed: int) -> float:
    """Generate the drive (when ``world`` has none); returns the seconds it took (0: reused)."""
    if (world / "world.json").is_file() and not (world / "INCOMPLETE").exists():
        return 0.0
    t0 = time.monotonic()
    cmd = [
        "nice",
        "-n",
        "5",
        str(BIN),
        "synth",
        "--town",
        "rural",
        "--seed",
        str(seed),
        "--drives",
        "1",
        "--frames",
        str(frames),
        "--size",
        str(size),
        "--margin",
        str(margin),
        "--out",
        str(world),
    ]
    if world.exists():
        cmd.append("--force")
    subprocess.run(cmd, check=True)
    return time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", type=Path, default=Path("outputs/bench_memory/world"))
    ap.add_argument("--frames", default="100,400", help="frame counts (stop=N), comma-separated")
    ap.add_argument("--cache", type=int, default=2, help="sat_cache_windows of every run")
    ap.add_argument("--mode", default="offline")
    ap.add_argument("--checkpoint", default="", help="SIBCL model (default: the bundled one)")
    ap.add_argument("--size", type=float, default=200.0, help="synth --size of a new world")
    ap.add_argument("--margin", type=float, default=60.0, help="synth --margin of a new world")
    ap.add_argument("--seed", type=int, default=11, help="synth --seed of a new world")
    ap.add_argument("--work", type=Path, help="run folders (default: a temporary folder)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("overrides", nargs="*", help="more smooth key=value")
    a = ap.parse_args(argv)
    counts = sorted(int(x) for x in a.frames.split(","))
    world = a.world.resolve()
    synth_s = make_world(world, counts[-1], a.size, a.margin, a.seed)
    drive = first_drive(world)
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_memory."))
    work.mkdir(parents=True, exist_ok=True)
    runs: dict[str, Any] = {}
    for n in counts:
        out = work / f"stop{n}"
        cmd = [
            "nice",
            "-n",
            "5",
            str(BIN),
            "smooth",
            "--data",
            str(world),
            "--drive",
            drive,
            "--mode",
            a.mode,
            "--out",
            str(out),
            *SIZES,
            f"sat_cache_windows={a.cache}",
            f"stop={n}",
            *a.overrides,
        ]
        if a.checkpoint:
            cmd[5:5] = ["--checkpoint", a.checkpoint]
        res = run_measured(cmd, work, work / f"stop{n}.log")
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
        res["n_frames"] = summary.get("n_frames")
        res["sat_cache"] = summary.get("sat_cache")
        res["length_m"] = (summary.get("metrics") or {}).get("length_m")
        res["frames_per_s"] = summary.get("frames_per_s")
        runs[str(n)] = res
        print(json.dumps({n: res}), file=sys.stderr, flush=True)
    first, last = runs[str(counts[0])], runs[str(counts[-1])]
    ratio = last["peak_rss_mb"] / first["peak_rss_mb"] if first["peak_rss_mb"] else None
    doc = {
        "world": str(world),
        "drive": drive,
        "synth_s": round(synth_s, 1),
        "mode": a.mode,
        "sat_cache_windows": a.cache,
        "runs": runs,
        "ratio": None if ratio is None else round(ratio, 3),
        "goal_ratio": GOAL_RATIO,
        "flat": ratio is not None and ratio <= GOAL_RATIO,
        "crosses_more_windows_than_cached": all(
            (r.get("sat_cache") or {}).get("windows_computed", 0) > a.cache for r in runs.values()
        ),
    }
    text = json.dumps(doc, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0 if all(r["rc"] == 0 for r in runs.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
