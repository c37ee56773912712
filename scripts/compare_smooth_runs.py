"""Paired comparison of two sets of sequential runs (the same drives), with block-bootstrap
intervals; print JSON.

    .venv/bin/python scripts/compare_smooth_runs.py --a A/suburb_211/offline A/rural_213/offline \
        --b B/suburb_211/offline B/rural_213/offline [--block 30] [--n-boot 2000]

Each run folder holds a ``frames.csv`` (``sibcl-fg smooth`` or ``scripts/bench_smooth.py``);
the k-th folder of ``--a`` is paired with the k-th of ``--b`` frame by frame. For the offline
estimate and the online pass: the pooled position error's median, 95th percentile and share
of frames over 1 m in A and in B, and B minus A with a 95 % interval from resampling blocks of
``--block`` consecutive frames (errors of neighbouring frames are not independent: a frame
bootstrap would give intervals far too narrow).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.frames_csv import read_frames_csv


def errors(run: Path) -> dict[str, np.ndarray]:
    """Per-frame position error (m) of the estimate and of the online pass of one run."""
    path = run / "frames.csv"
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (expected a run folder of sibcl-fg smooth)")
    try:
        cols = read_frames_csv(path)
    except DataError as err:
        raise SystemExit(str(err)) from None
    return {name: np.hypot(cols[prefix + "lateral_m"], cols[prefix + "longitudinal_m"])
            for name, prefix in (("offline", "err_"), ("online", "online_err_"))}  # fmt: skip


def stats(e: np.ndarray) -> np.ndarray:
    return np.array([np.median(e), np.percentile(e, 95), np.mean(e > 1.0)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", nargs="+", type=Path, required=True)
    ap.add_argument("--b", nargs="+", type=Path, required=True)
    ap.add_argument("--block", type=int, default=30, help="frames per bootstrap block")
    ap.add_argument("--n-boot", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if len(args.a) != len(args.b):
        raise SystemExit(f"--a has {len(args.a)} runs, --b {len(args.b)}: they must pair up")
    rng = np.random.default_rng(args.seed)
    result: dict = {"runs_a": [str(p) for p in args.a], "runs_b": [str(p) for p in args.b]}
    pairs = [(pa, pb, errors(pa), errors(pb)) for pa, pb in zip(args.a, args.b, strict=True)]
    for name in ("offline", "online"):
        a_blocks, b_blocks = [], []
        for pa, pb, err_a, err_b in pairs:
            ea, eb = err_a[name], err_b[name]
            if len(ea) != len(eb):
                raise SystemExit(f"{pa} has {len(ea)} frames, {pb} {len(eb)}: not the same drive")
            n = len(ea) // args.block * args.block
            a_blocks += list(ea[:n].reshape(-1, args.block))
            b_blocks += list(eb[:n].reshape(-1, args.block))
        A, B = np.array(a_blocks), np.array(b_blocks)
        boot = []
        for _ in range(args.n_boot):
            i = rng.integers(0, len(A), len(A))
            boot.append(stats(B[i].ravel()) - stats(A[i].ravel()))
        lo, hi = np.percentile(np.array(boot), [2.5, 97.5], axis=0)
        sa, sb = stats(A.ravel()), stats(B.ravel())
        result[name] = {
            key: {
                "a": float(sa[j]),
                "b": float(sb[j]),
                "b_minus_a": float(sb[j] - sa[j]),
                "ci95": [float(lo[j]), float(hi[j])],
            }
            for j, key in enumerate(("median_m", "p95_m", "share_over_1m"))
        }
        result[name]["n_frames"] = int(A.size)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
