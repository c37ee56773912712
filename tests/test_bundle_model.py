"""scripts/bundle_model.py: a checkpoint bundled as a model (no optimizer, the test-time model
config), into the package's assets or, with --out-dir, a candidate folder; a missing folder
is refused in one line before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from sibcl_fg.checkpoint import load_checkpoint, save_checkpoint
from sibcl_fg.models import ModelConfig


def _checkpoint(path: Path) -> Path:
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(model.parameters())
    return save_checkpoint(path, model, ModelConfig(), optimizer=opt, step=11,
                           train_config={"batch_size": 3})  # fmt: skip


def test_candidate_bundle_in_out_dir(tmp_path, run_script):
    ckpt = _checkpoint(tmp_path / "run" / "best.pt")
    out = tmp_path / "cand"
    out.mkdir()
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps({"lateral": 0.2}))
    res = run_script("bundle_model.py", ckpt, "--out-dir", out, "--name", "cand", "--model",
                     "solver.iterations=20", "norm_stats=batch", "--eval",
                     f"val={metrics}")  # fmt: skip
    assert res.returncode == 0, res.stderr
    bundle = load_checkpoint(out / "cand.pt")
    assert "optimizer" not in bundle and bundle["step"] == 11
    assert bundle["model_config"]["solver"]["iterations"] == 20
    assert bundle["model_config"]["norm_stats"] == "batch"
    assert bundle["extra"]["bundled_from"] == str(ckpt)
    assert json.loads((out / "cand_eval.json").read_text())["eval"]["val"] == {"lateral": 0.2}
    assert (out / "cand.yaml").read_text().strip() == "batch_size: 3"
    # the source weights are those of the checkpoint
    src = load_checkpoint(ckpt)
    for k, v in src["model"].items():
        assert torch.equal(bundle["model"][k], v)


def test_missing_out_dir_is_refused_in_one_line(tmp_path, run_script):
    ckpt = _checkpoint(tmp_path / "best.pt")
    res = run_script("bundle_model.py", ckpt, "--out-dir", tmp_path / "nope")
    assert res.returncode != 0
    assert res.stderr.strip() == f"--out-dir {tmp_path / 'nope'}: not a folder"
    assert not (tmp_path / "nope").exists()
