"""A killed ``smooth`` run resumes from its saved progress and gives the result of an
uninterrupted run; a resume with another config is refused naming the keys; the folder is
marked INCOMPLETE until the run completes and the progress file is removed then."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg import cli
from sibcl_fg.config import ConfigError
from sibcl_fg.eval.frames_csv import TEXT_COLUMNS
from sibcl_fg.io import INCOMPLETE
from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.sequential import SequentialLocalizer, load_smooth_config, read_frames_csv, smooth
from sibcl_fg.sequential.progress import PROGRESS_FILE, load_progress
from sibcl_fg.solver.lm import SolverConfig

SMALL = ["sample.image_size=[208,64]", "sample.n_points=300", "sample.sat_size_px=128",
         "sat_window_px=256", "sat_window_step_px=128", "progress=false",
         "checkpoint_every_frames=2"]  # fmt: skip


def _drive(root: Path) -> str:
    raw = root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]


def _cfg(root: Path, mode: str, *extra: str):
    return load_smooth_config(None, [*SMALL, *extra], root=str(root), drive=_drive(root),
                              mode=mode)  # fmt: skip


def _tiny_model() -> SIBCLModel:
    torch.manual_seed(0)
    cfg = ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=3))
    return SIBCLModel(cfg).eval()


def _killed_run(monkeypatch: pytest.MonkeyPatch, after: int, *args, **kwargs) -> None:
    """``smooth(*args, **kwargs)`` killed while it fuses frame ``after`` (0-based)."""
    fuse = SequentialLocalizer._fuse
    calls = []

    def dying(self, rec):
        if len(calls) == after:
            raise RuntimeError("killed")
        calls.append(rec.index)
        fuse(self, rec)

    with monkeypatch.context() as m:
        m.setattr(SequentialLocalizer, "_fuse", dying)
        with pytest.raises(RuntimeError, match="killed"):
            smooth(*args, **kwargs)


def _same_frames(a: Path, b: Path) -> None:
    """The same frames.csv and trajectory.csv up to float noise (KISS-ICP's threads sum in any
    order: two uninterrupted runs differ by ~1e-15 m in the odometry, ~1e-10 after the batch)."""
    fa, fb = read_frames_csv(a / "frames.csv"), read_frames_csv(b / "frames.csv")
    for c in fa:
        if c in TEXT_COLUMNS:
            assert list(fa[c]) == list(fb[c]), c
        else:
            np.testing.assert_allclose(
                fa[c], fb[c], rtol=1e-8, atol=1e-8, equal_nan=True, err_msg=c
            )
    ta, tb = (list(csv.reader((d / "trajectory.csv").read_text().splitlines())) for d in (a, b))
    assert ta[0] == tb[0] and len(ta) == len(tb)
    assert [r[0] for r in ta] == [r[0] for r in tb]  # frame names
    np.testing.assert_allclose(
        np.array(ta[1:])[:, 1:].astype(float),
        np.array(tb[1:])[:, 1:].astype(float),
        rtol=0,
        atol=1e-8,  # lat / lon: 1e-8 deg is 1 mm
    )


def _same_values(a, b, where: str) -> None:
    """Equal JSON values, numbers up to float noise."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same_values(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-8, abs=1e-8), where
    else:
        assert a == b, where


def _complete(out: Path) -> bool:
    return (
        (out / "summary.json").is_file()
        and not (out / INCOMPLETE).exists()
        and not (out / PROGRESS_FILE).exists()
    )


# the causal batch at every frame, with the fixes of the tiny model used and a gate so tight
# that the batch refutes the online estimate: restarts at frames 3 and 4 (2: the batch falls
# back to the odometry, the online estimate's own), the first of them replayed on the resume;
# no warm-up anchors, whose restarts would come first on these five frames
REBATCH = ("rebatch_every_frames=1", "fusion.fix.gate_chi2=1e-9", "fusion.fix.max_sigma_m=1e4",
           "anchor_warmup_frames=0")  # fmt: skip


ACCUMULATE = ("anchor_accumulate_frames=3",)  # anchor volumes come back from the progress


@pytest.mark.parametrize(("mode", "extra"), [("offline", ()), ("single", ()),
                                             ("offline", REBATCH),
                                             ("offline", ACCUMULATE)])  # fmt: skip
def test_a_killed_run_resumes_to_the_uninterrupted_result(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str, extra: tuple
) -> None:
    model = _tiny_model()
    full = tmp_path / "full"
    s_full = smooth(_cfg(synth_root, mode, *extra), full, model=model)
    assert _complete(full)
    if extra == REBATCH:
        assert s_full["online_restarts"]["rebatch"][:2] == ["0000000003", "0000000004"]
    if mode == "offline":  # the refused anchor restarts are listed by reason
        refused = s_full["online_restarts"]["anchors_refused"]
        assert set(refused) == {"dissent", "consensus", "probe"}

    out = tmp_path / "resumed"
    _killed_run(monkeypatch, 4, _cfg(synth_root, mode, *extra), out, model=model)
    # saved after frames 2 and 4; frame 5 was being fused: no output, marked incomplete
    assert (out / INCOMPLETE).is_file() and not (out / "summary.json").exists()
    saved = load_progress(out / PROGRESS_FILE)
    assert saved.done == 4 and [r.index for r in saved.records] == [0, 1, 2, 3]

    s = smooth(_cfg(synth_root, mode, *extra), out, model=model, resume=True)
    assert _complete(out)
    _same_frames(full, out)
    for key in ("n_frames", "fixes", "n_bridged", "frames_skipped", "metrics", "metrics_fixes",
                "metrics_prior", "metrics_online", "online_restarts"):  # fmt: skip
        _same_values(s.get(key), s_full.get(key), key)


def test_odometry_resumes_from_the_command_line(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    full = tmp_path / "full"
    smooth(_cfg(synth_root, "odometry"), full)
    out = tmp_path / "resumed"
    _killed_run(monkeypatch, 3, _cfg(synth_root, "odometry"), out)
    assert load_progress(out / PROGRESS_FILE).done == 2
    args = ["smooth", "--data", str(synth_root), "--drive", _drive(synth_root), "--mode",
            "odometry", "--out", str(out), "--resume", *SMALL]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 0
    assert _complete(out)
    _same_frames(full, out)
    assert json.loads((out / "summary.json").read_text())["n_frames"] == 5


def test_resume_with_another_config_names_the_keys(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    _killed_run(monkeypatch, 3, _cfg(synth_root, "odometry"), out)
    other = _cfg(synth_root, "odometry", "kiss.max_range_m=50", "stop=4", "progress=true")
    with pytest.raises(ConfigError) as err:
        smooth(other, out, resume=True)
    msg = str(err.value)
    assert "\n" not in msg and str(out / PROGRESS_FILE) in msg
    assert "kiss.max_range_m (100.0 -> 50.0)" in msg and "stop (None -> 4)" in msg
    assert "progress" not in msg.replace(PROGRESS_FILE, "")  # does not change the result
    assert (out / PROGRESS_FILE).is_file()  # left for a resume with the right config


def test_a_run_without_resume_starts_over(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    _killed_run(monkeypatch, 3, _cfg(synth_root, "odometry"), out)
    s = smooth(_cfg(synth_root, "odometry", "checkpoint_every_frames=0"), out)
    assert s["n_frames"] == 5 and _complete(out)


def test_records_round_trip_and_older_progress_keeps_its_restarts() -> None:
    """Records packed for the progress file unpack to the same restarts; a progress file from
    before ``restarted_by`` (a ``relocalized`` flag only, anchors its one cause then) unpacks
    with its anchor restarts."""
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.records import FrameRecord

    recs = [FrameRecord(k, str(k), 0.1 * k, np.zeros(3), np.zeros(2), 0.0) for k in range(3)]
    recs[1].restarted_by, recs[2].restarted_by = "anchors", "fixes"
    z = P._pack_records(recs)
    assert [r.restarted_by for r in P._unpack_records(z)] == ["", "anchors", "fixes"]
    old = {k: v for k, v in z.items() if k != "record.restarted_by"}
    old["record.relocalized"] = np.array([False, True, False])
    back = P._unpack_records(old)
    assert [r.restarted_by for r in back] == ["", "anchors", ""]
    assert [r.relocalized for r in back] == [False, True, False]
