"""Training, model, solver and search settings out of range are refused where the training
config is loaded, naming the dotted key; a search window wider than the satellite crop, a
``--resume`` with nothing to resume and a checkpoint that cannot be written (a full disk) are
expected errors naming the key or file, not tracebacks."""

from __future__ import annotations

import resource
import signal
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from sibcl_fg import cli
from sibcl_fg.config import ConfigError
from sibcl_fg.errors import OutputError

HUGE = "1000000000000"


def _main(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        cli.main(list(args))
    return int(exc.value.code or 0), capsys.readouterr().err


# --------------------------------------------------------------------------- range checks
@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.solver.iterations=" + HUGE, "model.solver.iterations: must be <= 1000"),
        ("model.solver.robust_scale=-1", "model.solver.robust_scale: must be > 0"),
        ("model.solver.robust_scale=0", "model.solver.robust_scale: must be > 0"),
        ("model.solver.fixed_lambda=-1", "model.solver.fixed_lambda: must be >= 0"),
        ("model.solver.stop_trans_m=-1", "model.solver.stop_trans_m: must be >= 0"),
        ("model.solver.stop_rot_rad=-1", "model.solver.stop_rot_rad: must be >= 0"),
        ("model.solver.min_points=0", "model.solver.min_points: must be >= 1"),
        ("model.solver.max_step_m=0", "model.solver.max_step_m: must be > 0"),
        ("model.search.window_m=" + HUGE, "model.search.window_m: must be > 0 and <= 1000"),
        ("model.search.upsample=" + HUGE, "model.search.upsample: must be >= 1 and <= 16"),
        ("model.search.n_points=" + HUGE, "model.search.n_points: must be >= 1 and <= 1e+06"),
        ("model.search.top_k=" + HUGE, "model.search.top_k: must be >= 1 and <= 1000"),
        ("model.pab_alpha=-1", "model.pab_alpha: must be >= 0"),
        ("model.beta_low=-1", "model.beta_low: must be >= 0"),
        ("model.loss_clamp=0", "model.loss_clamp: must be > 0"),
        ("data.val_crop_jitter_m=-1", "data.val_crop_jitter_m: must be >= 0 and <= 100"),
        ("data.val_crop_jitter_m=" + HUGE, "data.val_crop_jitter_m: must be >= 0 and <= 100"),
        ("optim.lr=-1", "optim.lr: must be > 0, got -1.0"),
        ("optim.lr=0", "optim.lr: must be > 0, got 0.0"),
        ("optim.betas=[-1,0.999]", "optim.betas[0]: must be >= 0 and < 1, got -1.0"),
        ("optim.betas=[0.9,1]", "optim.betas[1]: must be >= 0 and < 1, got 1.0"),
        ("optim.weight_decay=-1", "optim.weight_decay: must be >= 0"),
        ("optim.grad_clip=-1", "optim.grad_clip: must be >= 0, got -1.0"),
        ("batch_size=" + HUGE, "batch_size: must be >= 1 and <= 4096"),
        ("max_time_s=0", "max_time_s: must be > 0 (or null)"),
        ("max_time_s=-1", "max_time_s: must be > 0 (or null)"),
        ("num_workers=-1", "num_workers: must be >= 0 and <= 256"),
        ("num_workers=" + HUGE, "num_workers: must be >= 0 and <= 256"),
        ("log_every=0", "log_every: must be >= 1, got 0"),
        ("val_every=-1", "val_every: must be >= 0"),
        ("val_max_frames=0", "val_max_frames: must be >= 1 (or null)"),
        ("val_batch_size=0", "val_batch_size: must be >= 1 and <= 4096"),
        ("val_batch_size=" + HUGE, "val_batch_size: must be >= 1 and <= 4096"),
        ("checkpoint_every=0", "checkpoint_every: must be >= 1, got 0"),
        ("checkpoint_every=-1", "checkpoint_every: must be >= 1, got -1"),
    ],
)
def test_train_config_range_checks(override: str, message: str) -> None:
    from sibcl_fg.training.config import load_train_config

    with pytest.raises(ConfigError) as err:
        load_train_config(None, [override])
    assert str(err.value).startswith(message)


def test_train_config_bounds_keep_the_documented_values() -> None:
    """0 where it means something (no clipping, validate each epoch, never stop early), the
    bounds themselves and the shipped configs pass; just past a bound does not."""
    from sibcl_fg.training.config import load_train_config

    cfg = load_train_config(None, ["optim.grad_clip=0", "val_every=0", "max_time_s=null",
                                   "val_max_frames=null", "num_workers=256", "optim.betas=[0,0]",
                                   "model.solver.stop_trans_m=0", "model.pab_alpha=0",
                                   "batch_size=4096", "model.solver.iterations=1000",
                                   "data.val_crop_jitter_m=100"])  # fmt: skip
    assert (cfg.optim.grad_clip, cfg.val_every, cfg.max_time_s) == (0.0, 0, None)
    for path in sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml")):
        load_train_config(path)
    for bad in ["num_workers=257", "batch_size=4097", "model.solver.iterations=1001",
                "data.val_crop_jitter_m=100.5", "optim.betas=[0,1]"]:  # fmt: skip
        with pytest.raises(ConfigError, match=rf"^{bad.split('=')[0].replace('.', '[.]')}"):
            load_train_config(None, [bad])


@pytest.mark.parametrize(
    "override", ["optim.lr=-1", "optim.grad_clip=-1", "log_every=0", "checkpoint_every=0"]
)
def test_train_command_refuses_before_any_work(
    override: str, capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    cfg = tmp_path / "train.yaml"
    cfg.write_text(f"data:\n  root: {tmp_path / 'none'}\n")
    code, err = _main(capsys, "train", "--config", str(cfg), "--out", str(tmp_path / "out"),
                      override)  # fmt: skip
    key = override.split("=")[0]
    assert code == 2 and f"{cfg}: {key}: must be" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- crop vs window
def test_search_window_larger_than_the_crop_is_a_config_error() -> None:
    from sibcl_fg.solver.search import SearchConfig, check_search_fits_crop

    check_search_fits_crop(SearchConfig(window_m=10.0), 512, 0.2)  # +-51.2 m: fits
    with pytest.raises(ConfigError) as err:
        check_search_fits_crop(SearchConfig(window_m=10.0), 64, 0.2)  # +-6.4 m
    msg = str(err.value)
    assert msg.startswith("data.sample.sat_size_px: ") and "model.search.window_m" in msg
    assert "+-6.4 m" in msg and "+-10.0 m" in msg


def test_trainer_checks_the_crop_once_the_dataset_is_open(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from sibcl_fg.geometry.satellite import SatelliteProjection
    from sibcl_fg.training.config import load_train_config
    from sibcl_fg.training.trainer import Trainer

    cfg = load_train_config(None, ["data.sample.sat_size_px=64"])
    sample = SimpleNamespace(sat_proj=SatelliteProjection.from_gamma(0.2, 64))

    def build_datasets(self: Trainer) -> None:  # the dataset: one sample at 0.2 m/px
        self.train_ds, self.val_ds = [sample], None  # type: ignore[assignment]

    monkeypatch.setattr(Trainer, "build_datasets", build_datasets)
    ctx = SimpleNamespace(device=torch.device("cpu"), rank=0, world_size=1, is_main=True)
    with pytest.raises(ConfigError, match=r"^data\.sample\.sat_size_px: .*model\.search\.window_m"):
        Trainer(cfg, tmp_path / "out", ctx, progress=False).fit()  # type: ignore[arg-type]
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- resume, disk
def test_resume_without_a_run_is_a_clear_error(capsys: pytest.CaptureFixture, tmp_path: Path):
    out = tmp_path / "out"
    out.mkdir()
    cfg = tmp_path / "train.yaml"
    cfg.write_text(f"data:\n  root: {tmp_path / 'none'}\n")
    code, err = _main(capsys, "train", "--config", str(cfg), "--out", str(out), "--resume")
    assert code == 2 and "Traceback" not in err
    assert f"--resume: {out / 'last.pt'} not found (nothing to resume)" in err


@pytest.fixture
def small_disk() -> object:
    """Files of this process cannot grow beyond 64 KiB (writes fail with EFBIG, as on a
    full disk with ENOSPC) while the fixture is active."""
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, old_handler)


def test_checkpoint_on_a_full_disk_leaves_the_old_one(tmp_path: Path, small_disk) -> None:
    from sibcl_fg.checkpoint import save_checkpoint

    last = tmp_path / "last.pt"
    last.write_bytes(b"the earlier checkpoint")
    stale = tmp_path / ".last.pt.999999999.abc.tmp"  # left by a killed save
    stale.write_bytes(b"half")
    model = torch.nn.Linear(200, 200)  # 160 kB of weights
    with pytest.raises(OutputError) as err:
        save_checkpoint(last, model, {})
    assert str(err.value).startswith(f"{last}: cannot write the checkpoint: ")
    assert last.read_bytes() == b"the earlier checkpoint"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
