"""The config given to ``smooth`` is never changed: the fix calibration goes into the run's own
copy (recorded in summary.json and config.yaml), the caller's stays as it was."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch
import yaml

from sibcl_fg.config import to_dict
from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.sequential import load_smooth_config, smooth
from sibcl_fg.solver.lm import SolverConfig


def _drive(root: Path) -> str:
    raw = root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]


def test_smooth_leaves_the_callers_config_unchanged(synth_root: Path, tmp_path: Path) -> None:
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"cov_scale": 7.5}))
    cfg = load_smooth_config(
        None,
        ["sample.image_size=[208,64]", "sample.n_points=300", "sample.sat_size_px=128",
         "sat_window_px=256", "sat_window_step_px=128", "progress=false", "stop=3",
         "fusion.fix.cov_scale=2", f"calibration={calib}"],
        root=str(synth_root), drive=_drive(synth_root), mode="single",
    )  # fmt: skip
    before = copy.deepcopy(to_dict(cfg))
    torch.manual_seed(0)
    model = SIBCLModel(ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=2)))
    out = tmp_path / "run"
    summary = smooth(cfg, out, model=model.eval())
    assert to_dict(cfg) == before and cfg.fusion.fix.cov_scale == 2
    assert summary["calibration"] == {"file": str(calib), "cov_scale": 7.5,
                                      "effective_cov_scale": 15.0,
                                      "factor_inflation": 1.0,
                                      "online_factor_inflation": 1.0}  # fmt: skip
    # the run's config.yaml is the config it ran with (the calibration applied)
    assert yaml.safe_load((out / "config.yaml").read_text())["fusion"]["fix"]["cov_scale"] == 15.0
