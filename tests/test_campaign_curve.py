"""scripts/campaign_curve.py: validation lines of different protocols become rows of different
sources, a rescore lands at best.pt's step."""

from __future__ import annotations

import csv
import json


def _val(step: int, pos: float, kind: str = "val", **protocol) -> dict:
    e = {"kind": kind, "step": step, "time": 36.0 * step,
         "val": {"position_median_m": pos, "n_frames": 3}}  # fmt: skip
    if protocol:
        e["protocol"] = {"sat_size_px": 512, "n_points": 5000, **protocol}
    return e


def test_sources_per_protocol_and_rescore_at_best_step(tmp_path, run_script):
    lines = [
        {"kind": "train", "step": 10, "time": 360.0},
        _val(10, 2.0),  # before the protocol was logged
        _val(20, 1.5, norm_stats="running"),
        _val(30, 1.2, norm_stats="batch"),
        {
            **_val(40, 1.1, "val_rescore", norm_stats="batch", solver_iterations=20),
            "best_step": 30,
        },  # fmt: skip
        _val(50, 0.9, norm_stats="batch", solver_iterations=20, image_size=[416, 128]),
        {
            **_val(
                55,
                0.6,
                "val_rescore",
                norm_stats="batch",
                solver_iterations=20,
                image_size=[624, 192],
            ),
            "best_step": 50,
        },  # fmt: skip
    ]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(e) + "\n" for e in lines))
    out = tmp_path / "curve.csv"
    res = run_script("campaign_curve.py", "--log", log, "--out", out, "--png", tmp_path / "c.png")
    assert res.returncode == 0, res.stderr
    rows = [(int(r["step"]), r["source"], float(r["position_median_m"]))
            for r in csv.DictReader(open(out, newline=""))]  # fmt: skip
    assert rows == [
        (10, "train_val", 2.0),
        (20, "val_512px_5000pts", 1.5),
        (30, "val_512px_5000pts_bnbatch", 1.2),
        (30, "val_512px_5000pts_bnbatch_it20", 1.1),
        (50, "val_512px_5000pts_bnbatch_it20", 0.9),
        (50, "val_512px_5000pts_bnbatch_it20_img624x192", 0.6),
    ]


def test_worst_drive_column_names_the_drive_that_got_worse(tmp_path, run_script):
    by = lambda a, b: {"d/a": {"position_m": a}, "d/b": {"position_m": b}}  # noqa: E731
    lines = [
        {"kind": "train", "step": 10, "time": 360.0},
        {**_val(10, 0.30, norm_stats="batch"), "val_by_drive": by(0.25, 0.35)},
        {**_val(20, 0.28, norm_stats="batch"), "val_by_drive": by(0.20, 0.50)},
        _val(30, 0.27, norm_stats="batch"),  # a line without the drives' medians
    ]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(e) + "\n" for e in lines))
    out = tmp_path / "curve.csv"
    res = run_script("campaign_curve.py", "--log", log, "--out", out, "--png", tmp_path / "c.png")
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader(open(out, newline="")))
    got = [(r["position_median_m"], r["worst_drive_position_m"], r["worst_drive"]) for r in rows]
    # the pooled median falls from 10 to 20 while drive b gets worse
    assert got == [("0.3", "0.35", "d/b"), ("0.28", "0.5", "d/b"), ("0.27", "", "")]
