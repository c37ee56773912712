"""Evaluation: metrics.json / per_frame.csv, sampled priors, camera-axes errors, sharding."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.checkpoint import save_checkpoint
from sibcl_fg.eval.per_frame import CSV_COLUMNS, read_per_frame_csv

REPO = Path(__file__).resolve().parents[1]
ISSUE_KEYS = ["n_frames", "n_failed", "lateral", "longitudinal", "yaw", "runtime_ms"]
TINY_SAMPLE = {"image_size": [128, 48], "sat_size_px": 64, "n_points": 128}


# --------------------------------------------------------------------------- shared world
@pytest.fixture(scope="session")
def world_root(synth_root: Path) -> Path:
    """The session's small synthetic world (``tests/conftest.py``)."""
    return synth_root


# --------------------------------------------------------------------------- stand-in model
class StandIn(torch.nn.Module):
    """SIBCLModel's interface; pose = prior + a learned correction from both images."""

    def __init__(self, cfg=None) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=4)
        self.head = torch.nn.Linear(8, 3)

    def forward(self, batch):
        t0 = time.perf_counter()
        g = self.conv(batch.image).mean((2, 3))
        s = self.conv(batch.satellite).mean((2, 3))
        pose = batch.pose_init.data + 0.1 * self.head(torch.cat([g, s], -1))
        n = pose.shape[0]
        failed = torch.zeros(n, dtype=torch.bool)
        failed[0] = True
        cov = torch.diag(torch.tensor([0.04, 0.09, 1e-4])).expand(n, 3, 3)
        ms = (time.perf_counter() - t0) * 1e3
        return {"pose": pose, "failed": failed, "covariance": cov,
                "timing": {"gafe_ms": ms, "lm_ms": ms}}  # fmt: skip

    def loss(self, batch, pred):
        total = (pred["pose"] - batch.pose_gt.data).square().mean()
        return {"total": total, "rprb": total, "pab": total * 0, "beta": total * 0}


def _standin_checkpoint(path: Path) -> Path:
    from sibcl_fg.models import ModelConfig

    torch.manual_seed(0)
    train_config = {"data": {"dataset": "kitti", "layout": "tiles", "sample": TINY_SAMPLE}}
    return save_checkpoint(path, StandIn(), ModelConfig(), train_config=train_config, step=7)


@pytest.fixture(scope="module")
def standin_ckpt(tmp_path_factory) -> Path:
    return _standin_checkpoint(tmp_path_factory.mktemp("ckpt") / "standin.pt")


def _eval(world_root, split, ckpt, out, seed=0, **kw):
    from sibcl_fg.evaluate import evaluate

    return evaluate(world_root, split, ckpt, seed, out, model_factory=StandIn,
                    progress=False, **kw)  # fmt: skip


def _split_keys(path: Path) -> list[str]:
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------- tests
def test_evaluate_writes_metrics_and_per_frame(world_root, standin_ckpt, tmp_path, capsys):
    split = world_root / "test1_files.txt"
    out = tmp_path / "eval"
    m = _eval(world_root, split, standin_ckpt, out)
    doc = json.loads((out / "metrics.json").read_text())
    assert doc == json.loads(json.dumps(m))
    assert list(doc)[:6] == ISSUE_KEYS
    assert doc["n_frames"] == 5 and doc["n_failed"] == 5  # the stand-in flags every batch's 1st
    for axis in ("lateral", "longitudinal", "yaw"):
        assert set(doc[axis]) == {"median", "recall"}
    assert list(doc["lateral"]["recall"]) == ["0.25", "0.5", "1", "2"]
    assert list(doc["longitudinal"]["recall"]) == ["0.25", "0.5", "1", "2"]
    assert list(doc["yaw"]["recall"]) == ["1", "2", "4"]
    assert set(doc["runtime_ms"]) == {"gafe", "lm"} and doc["runtime_ms"]["gafe"] > 0
    assert doc["meta"]["checkpoint_step"] == 7
    rows = read_per_frame_csv(out / "per_frame.csv")
    header = (out / "per_frame.csv").read_text().splitlines()[0].split(",")
    assert header == list(CSV_COLUMNS)
    assert [r["frame_id"] for r in rows] == _split_keys(split)
    assert [r["index"] for r in rows] == list(range(5))
    r = rows[0]
    assert (r["cov_ee"], r["cov_nn"], r["cov_yy"], r["cov_en"]) == pytest.approx(
        (0.04, 0.09, 1e-4, 0.0)
    )
    # metrics are the statistics of the CSV's final errors
    lat = np.abs([r["lateral_m"] for r in rows])
    assert doc["lateral"]["median"] == pytest.approx(float(np.median(lat)))
    assert doc["initial"]["yaw"]["median"] == pytest.approx(
        float(np.median(np.abs([r["init_yaw_deg"] for r in rows])))
    )
    # the true IMU position converted back to WGS84 is the OXTS fix of the frame
    for r in rows:
        date, drive, frame = r["frame_id"].split("/")
        oxts = world_root / "raw_data" / date / drive / "oxts" / "data" / frame.replace(
            ".png", ".txt")  # fmt: skip
        lat0, lon0, *_ = (float(v) for v in oxts.read_text().split()[:6])
        assert r["gt_lat_deg"] == pytest.approx(lat0, abs=1e-8)
        assert r["gt_lon_deg"] == pytest.approx(lon0, abs=1e-8)
        assert -180.0 <= r["est_yaw_deg"] <= 180.0
    cfg_text = (out / "config.yaml").read_text()
    assert "eval:" in cfg_text and "model:" in cfg_text and "sat_size_px: 64" in cfg_text
    printed = capsys.readouterr().out
    assert "| SIBCL (ours) |" in printed


def test_split_without_offsets_gets_reproducible_priors(world_root, standin_ckpt, tmp_path):
    split = tmp_path / "frames.txt"  # lines without offsets, plus a comment and a blank line
    keys = _split_keys(world_root / "train_files.txt")[:3]
    split.write_text("# three frames\n" + "\n".join(keys) + "\n\n")

    def init_errors(seed: int, name: str, **kw) -> np.ndarray:
        _eval(world_root, split, standin_ckpt, tmp_path / name, seed, **kw)
        rows = read_per_frame_csv(tmp_path / name / "per_frame.csv")
        assert [r["frame_id"] for r in rows] == keys
        return np.array([[r[f"init_{a}"] for a in ("lateral_m", "longitudinal_m", "yaw_deg")]
                         for r in rows])  # fmt: skip

    a = init_errors(1, "a")
    b = init_errors(1, "b")
    c = init_errors(2, "c")
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(np.abs(a[:, 2]) <= 30.0 + 1e-6)  # the default +-30 deg box
    small = init_errors(1, "small", init_lateral_m=1.0, init_longitudinal_m=1.0, init_yaw_deg=0.0)
    assert np.all(np.abs(small[:, :2]) <= 1.0 + 1e-4) and np.allclose(small[:, 2], 0, atol=1e-4)
    zero = init_errors(1, "zero", init_lateral_m=0.0, init_longitudinal_m=0.0, init_yaw_deg=0.0)
    np.testing.assert_allclose(zero, 0.0, atol=1e-4)


def test_split_offsets_are_used_regardless_of_seed(world_root, standin_ckpt, tmp_path):
    split = world_root / "test1_files.txt"
    _eval(world_root, split, standin_ckpt, tmp_path / "s1", 1)
    _eval(world_root, split, standin_ckpt, tmp_path / "s2", 2, overrides=["batch_size=2"])
    r1 = read_per_frame_csv(tmp_path / "s1" / "per_frame.csv")
    r2 = read_per_frame_csv(tmp_path / "s2" / "per_frame.csv")
    for x, y in zip(r1, r2, strict=True):
        for k in ("init_lateral_m", "init_longitudinal_m", "init_yaw_deg"):
            assert x[k] == pytest.approx(y[k], abs=1e-5)
    # a test line's yaw offset is -10 c deg (split_offsets_to_init)
    cs = [float(line.split()[3]) for line in split.read_text().splitlines()]
    assert [r["init_yaw_deg"] for r in r1] == pytest.approx([-10 * c for c in cs], abs=1e-3)


def test_frame_errors_are_camera_axes(world_root):
    from sibcl_fg.data.registry import make_dataset
    from sibcl_fg.data.sample import collate_samples
    from sibcl_fg.eval.metrics import frame_errors
    from sibcl_fg.geometry.map_pose import heading_of

    ds = make_dataset("kitti", {"root": world_root, "split": "test1", "layout": "tiles",
                                "sample": TINY_SAMPLE})  # fmt: skip
    batch = collate_samples([ds[0], ds[1]])
    gt = batch.pose_gt.data.double()
    zero = frame_errors(batch, gt)
    for k in ("lateral", "longitudinal", "yaw_deg", "east", "north"):
        np.testing.assert_allclose(zero[k], 0.0, atol=1e-5)
    h = heading_of(batch.T_cam2enu().R, 2).double()  # true camera heading
    right = torch.stack([torch.sin(h), -torch.cos(h), torch.zeros_like(h)], -1)
    fwd = torch.stack([torch.cos(h), torch.sin(h), torch.zeros_like(h)], -1)
    e = frame_errors(batch, gt + 1.5 * right - 0.5 * fwd)
    np.testing.assert_allclose(e["lateral"], 1.5, atol=1e-4)
    np.testing.assert_allclose(e["longitudinal"], -0.5, atol=1e-4)
    np.testing.assert_allclose(e["yaw_deg"], 0.0, atol=1e-6)
    # the same offset in the map frame (east, north)
    d_en = (1.5 * right - 0.5 * fwd)[:, :2].numpy()
    np.testing.assert_allclose(np.stack([e["east"], e["north"]], -1), d_en, atol=1e-4)
    np.testing.assert_allclose(e["heading_deg"], np.degrees(h.numpy()), atol=1e-4)
    turn = gt + torch.tensor([0.0, 0.0, math.radians(359.0)], dtype=gt.dtype)
    np.testing.assert_allclose(frame_errors(batch, turn)["yaw_deg"], -1.0, atol=1e-4)


def test_missing_checkpoint_is_a_clear_error(world_root, tmp_path, monkeypatch):
    import sibcl_fg.checkpoint
    import sibcl_fg.evaluate as ev
    from sibcl_fg.checkpoint import CheckpointError

    monkeypatch.setattr(
        sibcl_fg.checkpoint, "DEFAULT_CHECKPOINT", tmp_path / "absent" / "sibcl_default.pt"
    )
    with pytest.raises(FileNotFoundError, match="sibcl_default.pt"):
        ev.evaluate(world_root, world_root / "test1_files.txt", None, 0, tmp_path / "o")
    (tmp_path / "junk.pt").write_text("junk")
    with pytest.raises(CheckpointError, match="junk.pt"):
        ev.evaluate(world_root, world_root / "test1_files.txt", tmp_path / "junk.pt", 0,
                    tmp_path / "o")  # fmt: skip


def _cli(*args: str, nproc: int = 1, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if nproc == 1:
        cmd = [sys.executable, "-m", "sibcl_fg.cli", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc),
               "--standalone", "-m", "sibcl_fg.cli", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=REPO)  # fmt: skip


@pytest.mark.slow
def test_sharded_evaluation_equals_single_process(world_root, tmp_path):
    """The real model (tiny, untrained) through the CLI on 1 and on 2 processes."""
    from sibcl_fg.models import ModelConfig, SIBCLModel
    from sibcl_fg.solver.lm import SolverConfig
    from sibcl_fg.solver.search import SearchConfig

    torch.manual_seed(0)
    # the 64 px crop is +-6.3 m: the search window must fit inside it
    cfg = ModelConfig(channels=(8, 8, 4), solver=SolverConfig(iterations=2),
                      search=SearchConfig(window_m=5.0))  # fmt: skip
    ckpt = save_checkpoint(
        tmp_path / "tiny.pt",
        SIBCLModel(cfg),
        cfg,
        train_config={"data": {"layout": "tiles", "sample": TINY_SAMPLE}},
    )
    split = tmp_path / "frames.txt"  # 5 frames with offsets + 2 without: uneven shards
    split.write_text(
        (world_root / "test1_files.txt").read_text()
        + "\n".join(_split_keys(world_root / "train_files.txt")[:2])
        + "\n"
    )
    common = ["evaluate", "--data", str(world_root), "--split", str(split), "--checkpoint",
              str(ckpt), "--init-seed", "3", "device=cpu"]  # fmt: skip
    one = _cli(*common, "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    assert "| SIBCL (ours) |" in one.stdout
    two = _cli(*common, "--out", str(tmp_path / "two"), nproc=2)
    assert two.returncode == 0, two.stdout[-3000:] + two.stderr[-3000:]
    m1 = json.loads((tmp_path / "one" / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert m1["n_frames"] == m2["n_frames"] == 7
    assert m2["meta"]["world_size"] == 2
    for key in ("meta", "runtime_ms"):
        m1.pop(key), m2.pop(key)
    assert _close(m1, m2), (m1, m2)
    r1 = read_per_frame_csv(tmp_path / "one" / "per_frame.csv")
    r2 = read_per_frame_csv(tmp_path / "two" / "per_frame.csv")
    assert [r["frame_id"] for r in r1] == [r["frame_id"] for r in r2]
    for x, y in zip(r1, r2, strict=True):
        for k in CSV_COLUMNS:
            if k not in ("gafe_ms", "lm_ms", "search_ms"):
                assert _close(x[k], y[k]), (k, x[k], y[k])


def _close(a, b, tol=1e-6) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=tol, abs_tol=tol) or (math.isnan(a) and math.isnan(b))
    return a == b
