"""scripts/set_model_config.py: a checkpoint copy with model config keys set, weights kept."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch

from sibcl_fg.checkpoint import load_checkpoint, save_checkpoint
from sibcl_fg.models import ModelConfig, SIBCLModel

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "set_model_config.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_sets_keys_keeps_weights_and_refuses_bad_input(tmp_path: Path) -> None:
    cfg = ModelConfig(channels=(16, 16, 8))
    src = save_checkpoint(tmp_path / "a.pt", SIBCLModel(cfg), cfg, step=7)
    res = _run(str(src), str(tmp_path / "b.pt"), "norm_stats=batch", "solver.iterations=9")
    assert res.returncode == 0, res.stderr
    a, b = load_checkpoint(src), load_checkpoint(tmp_path / "b.pt")
    assert a["model_config"]["norm_stats"] == "running"
    assert b["model_config"]["norm_stats"] == "batch"
    assert b["model_config"]["solver"]["iterations"] == 9 and b["step"] == 7
    for k, v in a["model"].items():
        assert torch.equal(b["model"][k], v), k
    for args, msg in (
        ((str(src), str(tmp_path / "c.pt"), "norm_stats=instance"), "norm_stats: expected one"),
        ((str(src), str(tmp_path / "c.pt"), "no_such_key=1"), "unknown config key"),
        ((str(src), str(src), "norm_stats=batch"), "is the input checkpoint (pass --in-place)"),
    ):
        res = _run(*args)
        assert res.returncode != 0 and msg in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "c.pt").exists()
    assert load_checkpoint(src)["model_config"]["norm_stats"] == "running"
