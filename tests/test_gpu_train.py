"""scripts/gpu_train.py end to end on the CPU at a tiny size: worlds made in parallel, merged,
a budgeted training from the bundled weights, checkpoints, log and summary written; a rerun
with --resume keeps the towns and continues the run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--towns", "1", "--drives", "1", "--frames", "4", "--val-towns", "1", "--val-frames", "3",
    "--size", "100", "--margin", "60", "--jobs", "2", "--minutes", "5", "--device", "cpu",
    "batch_size=1", "data.sample.image_size=[128,64]", "data.sample.sat_size_px=128",
    "data.sample.n_points=200", "model.search.window_m=4", "model.search.window_yaw_deg=10",
    "val_every=2", "val_max_frames=2", "checkpoint_every=1", "log_every=1", "num_workers=0",
]  # fmt: skip


def _run(out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "scripts" / "gpu_train.py"), "--out", str(out), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)


def test_gpu_train_script_at_a_tiny_size_on_cpu(tmp_path: Path) -> None:
    out = tmp_path / "gpu"
    opts = TINY[:20]  # the script's own options
    over = TINY[20:]
    # a step budget, the wall clock only a cap: the outcome does not depend on the load
    r = _run(out, *opts, *over, "max_steps=2")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for f in ("train/last.pt", "train/best.pt", "train/log.jsonl", "train/config.yaml",
              "summary.json", "train_all/train_files.txt", "train_all/val_files.txt"):  # fmt: skip
        assert (out / f).is_file(), f
    doc = json.loads((out / "summary.json").read_text())
    assert doc["train"]["step"] >= 1 and doc["towns"] == ["train_downtown_101"]
    assert "init_weights=" in " ".join(doc["overrides"])
    log = [json.loads(ln) for ln in (out / "train" / "log.jsonl").read_text().splitlines()]
    assert any(e["kind"] == "train" for e in log) and any(e["kind"] == "val" for e in log)
    # a rerun resumes: the towns are kept, the step count grows
    r2 = _run(out, *opts, "--resume", *over, "max_steps=4")
    assert r2.returncode == 0, r2.stdout[-3000:] + r2.stderr[-3000:]
    assert "train_downtown_101: kept" in r2.stderr + r2.stdout
    doc2 = json.loads((out / "summary.json").read_text())
    assert doc2["train"]["step"] > doc["train"]["step"]
    # bad options are refused before any work
    bad = _run(tmp_path / "bad", "--towns", "0")
    assert bad.returncode != 0 and "--towns must be >= 1" in bad.stderr
