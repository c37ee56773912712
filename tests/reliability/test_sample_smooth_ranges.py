"""Sample, smooth, fusion, evaluate and device settings out of range are refused where the
config is loaded, naming the dotted key (they crashed later in cv2 / torch / a division, or
ran silently with a nonsense setting), and ``evaluate`` never leaves a folder that looks
complete after a failed write (``metrics.json`` is written last, ``INCOMPLETE`` until then)."""

from __future__ import annotations

import errno
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from sibcl_fg.config import ConfigError, load_config
from sibcl_fg.errors import DataError, OutputError

SMOOTH_BAD = [
    ("sample.image_size=[0,32]", "sample.image_size (w px): must be >= 16 and <= 8192, got 0"),
    ("sample.image_size=[96,9000]", "sample.image_size (h px): must be >= 16 and <= 8192"),
    ("sample.n_points=1000000000000", "sample.n_points: must be >= 1 and <= 1e+06"),
    ("sample.sat_size_px=1000000000000", "sample.sat_size_px: must be >= 16 and <= 8192"),
    ("sample.init.yaw_deg=-30", "sample.init.yaw_deg: must be >= 0 and <= 180, got -30.0"),
    ("sample.init.yaw_deg=181", "sample.init.yaw_deg: must be >= 0 and <= 180, got 181.0"),
    ("sample.init.lateral_m=-1", "sample.init.lateral_m: must be >= 0 and <= 1000"),
    ("sample.init.longitudinal_m=1e12", "sample.init.longitudinal_m: must be >= 0 and <= 1000"),
    ("kiss.max_threads=1000000000000", "kiss.max_threads: must be >= 0 and <= 1024"),
    ("fusion.odom.sigma_xy_m=-1", "fusion.odom.sigma_xy_m: must be > 0, got -1.0"),
    ("fusion.odom.sigma_yaw_deg=0", "fusion.odom.sigma_yaw_deg: must be > 0, got 0.0"),
    ("fusion.odom.cv_sigma_xy_m=0", "fusion.odom.cv_sigma_xy_m: must be > 0"),
    ("fusion.odom.cv_sigma_yaw_deg=-1", "fusion.odom.cv_sigma_yaw_deg: must be > 0"),
    ("fusion.odom.sigma_xy_per_m=-1", "fusion.odom.sigma_xy_per_m: must be >= 0"),
    ("fusion.odom.sigma_yaw_per_deg=-1", "fusion.odom.sigma_yaw_per_deg: must be >= 0"),
    ("fusion.odom.sigma_yaw_per_m=-1", "fusion.odom.sigma_yaw_per_m: must be >= 0"),
    ("fusion.fix.gate_chi2=-1", "fusion.fix.gate_chi2: must be > 0, got -1.0"),
    ("fusion.fix.gate_max_sigma_m=0", "fusion.fix.gate_max_sigma_m: must be > 0"),
    ("fusion.fix.robust_k=0", "fusion.fix.robust_k: must be > 0"),
    ("fusion.fix.robust=fancy", "fusion.fix.robust: expected one of cauchy, huber, gm, none"),
    ("fusion.isam_relinearize_threshold=-1", "fusion.isam_relinearize_threshold: must be >= 0"),
    ("fusion.isam_relinearize_skip=0", "fusion.isam_relinearize_skip: must be >= 1, got 0"),
    ("fix_search_min_m=0", "fix_search_min_m: must be > 0 and <= 1000, got 0"),
    ("kiss.min_z_m=.inf", "kiss.min_z_m: must be >= -1000 and <= 1000 (or null), got inf"),
    ("fusion.fix.confirm_first=-1", "fusion.fix.confirm_first: must be >= 0 and <= 1000"),
    ("anchor_every_frames=-1", "anchor_every_frames: must be >= 0, got -1"),
    ("anchor_warmup_frames=-1", "anchor_warmup_frames: must be >= 0 and <= 100000, got -1"),
    (
        "anchor_accumulate_frames=-3",
        "anchor_accumulate_frames: must be >= 0 and <= 100000, got -3",
    ),
    ("anchor_relocalize_after=5000", "anchor_relocalize_after: must be >= 0 and <= 1000"),
    ("anchor_agree_m=0", "anchor_agree_m: must be > 0 and <= 1000, got 0"),
    ("anchor_restart_sigma_m=-1", "anchor_restart_sigma_m: must be >= 0 and <= 1000, got -1"),
    ("anchor_consensus_veto=1.5", "anchor_consensus_veto: must be >= 0 and <= 1, got 1.5"),
    ("anchor_probe_frames=-2", "anchor_probe_frames: must be >= 0 and <= 1000, got -2"),
    ("anchor_probe_margin=.nan", "anchor_probe_margin: must be >= 0 and <= 1000"),
    ("anchor_agree_deg=200", "anchor_agree_deg: must be > 0 and <= 180, got 200"),
    ("dissent_relocalize_after=-1", "dissent_relocalize_after: must be >= 0 and <= 1000"),
    ("anchor_dissent_check=maybe", "anchor_dissent_check"),
    ("rebatch_every_frames=-1", "rebatch_every_frames: must be >= 0 and <= 100000, got -1"),
    ("rebatch_window_frames=1", "rebatch_window_frames: must be >= 2 and <= 100000, got 1"),
    (
        "fusion.fallback.referee_keep_share=1.5",
        "fusion.fallback.referee_keep_share: must be >= 0 and <= 1, got 1.5",
    ),
    ("sat_cache_windows=0", "sat_cache_windows: must be >= 1, got 0"),
    ("sat_window_step_px=0", "sat_window_step_px: must be >= 1 and <= 768, got 0"),
    ("sat_window_step_px=1000", "sat_window_step_px: must be >= 1 and <= 768, got 1000"),
    ("sat_window_px=1000000000000", "sat_window_px: must be >= 16 and <= 16384"),
    ("sat_scale=0", "sat_scale: must be >= 1 and <= 4, got 0"),
    ("sat_zoom=0", "sat_zoom: must be >= 10 and <= 23, got 0"),
    ("sat_zoom=99", "sat_zoom: must be >= 10 and <= 23, got 99"),
    ("outages_s=[[5,1]]", "outages_s[0]: expected [start_s, end_s] with 0 <= start_s < end_s"),
    ("outages_s=[[1,5],[-1,2]]", "outages_s[1]: expected [start_s, end_s]"),
    ("fix_outlier_range_m=[-5,30]", "fix_outlier_range_m: expected [lo_m, hi_m] with 0 <="),
    ("fix_outlier_range_m=[0,0]", "fix_outlier_range_m: expected [lo_m, hi_m]"),
    ("fix_outlier_range_m=[30,5]", "fix_outlier_range_m: expected [lo_m, hi_m]"),
    ("device=tpu", "device: expected one of auto, cpu, cuda, cuda:N, mps, got 'tpu'"),
]


@pytest.mark.parametrize(("override", "message"), SMOOTH_BAD)
def test_smooth_refuses_at_load(override: str, message: str) -> None:
    from sibcl_fg.sequential import load_smooth_config

    with pytest.raises(ConfigError) as err:
        load_smooth_config(None, [override])
    assert str(err.value).startswith(f"smooth config: {message}"), str(err.value)


@pytest.mark.parametrize(("override", "message"), SMOOTH_BAD[:8] + SMOOTH_BAD[-8:-1])
def test_demo_refuses_its_smooth_settings(override: str, message: str) -> None:
    from sibcl_fg.demo import DemoConfig

    with pytest.raises(ConfigError) as err:
        load_config(DemoConfig, None, [f"smooth.{override}"])
    assert str(err.value).startswith(f"smooth.{message}"), str(err.value)


def test_smooth_keeps_the_documented_values() -> None:
    """Zero where it means something, the widest bounds, and the new checks at once (the
    last line was refused only by cv2 / torch / a division before)."""
    from sibcl_fg.sequential import load_smooth_config

    cfg = load_smooth_config(None, [
        "sample.init.lateral_m=0", "sample.init.yaw_deg=180", "kiss.max_threads=0",
        "fusion.odom.sigma_xy_per_m=0", "fusion.isam_relinearize_threshold=0",
        "outages_s=[[0,5],[7,7.5]]", "fix_outlier_range_m=[0,5]", "sat_zoom=23",
        "sat_scale=4", "device=cuda:1", "fusion.fix.robust=none",
    ])  # fmt: skip
    assert (cfg.sat_zoom, cfg.device, cfg.fusion.fix.robust) == (23, "cuda:1", "none")
    with pytest.raises(ConfigError, match="sat_cache_windows"):
        load_smooth_config(None, ["sat_cache_windows=0"])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.sample.image_size=[0,0]", "data.sample.image_size (w px): must be >= 16"),
        ("data.sample.init.lateral_m=-10", "data.sample.init.lateral_m: must be >= 0"),
        ("data.sample.init.yaw_deg=1e12", "data.sample.init.yaw_deg: must be >= 0 and <= 180"),
        ("data.sample.n_points=1000000000000", "data.sample.n_points: must be >= 1 and <= 1e+06"),
        ("data.sample.sat_size_px=-1", "data.sample.sat_size_px: must be >= 16 and <= 8192"),
    ],
)
def test_train_sample_keys_refused_at_load(override: str, message: str) -> None:
    from sibcl_fg.training.config import TrainConfig

    with pytest.raises(ConfigError) as err:
        load_config(TrainConfig, None, [override])
    assert message in str(err.value), str(err.value)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("batch_size=0", "batch_size: must be >= 1 and <= 4096, got 0"),
        ("batch_size=1000000000000", "batch_size: must be >= 1 and <= 4096"),
        ("num_workers=-1", "num_workers: must be >= 0 and <= 256, got -1"),
        ("num_workers=1000000000000", "num_workers: must be >= 0 and <= 256"),
        ("max_frames=0", "max_frames: must be >= 1 (or null), got 0"),
        ("device=tpu", "device: expected one of auto, cpu, cuda, cuda:N, mps"),
        ("sample.image_size=[-1,-1]", "sample.image_size (w px): must be >= 16"),
        ("sample.init.yaw_deg=-1", "sample.init.yaw_deg: must be >= 0 and <= 180"),
    ],
)
def test_evaluate_config_refused_at_load(tmp_path: Path, override: str, message: str) -> None:
    from sibcl_fg.evaluate import resolve_eval_config

    with pytest.raises(ConfigError) as err:
        resolve_eval_config(tmp_path, tmp_path / "split.txt", tmp_path / "m.pt", {}, 0,
                            overrides=[override])  # fmt: skip
    assert message in str(err.value), str(err.value)


def test_resolve_device_names_the_accepted_values() -> None:
    from sibcl_fg.runtime import resolve_device

    for bad in ("tpu", "cuda:x", "gpu", ""):
        with pytest.raises(ConfigError, match=r"^device: expected one of auto, cpu, cuda"):
            resolve_device(bad)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("cuda:1").index == 1


def test_smooth_refuses_a_search_window_wider_than_the_crop() -> None:
    """+-40 m does not fit a 128 px crop at zoom 18, scale 2 (+-12.5 m at 49 deg): refused
    when the fixer is made (before the first frame), naming both keys."""
    from sibcl_fg.geometry.geodesy import LocalFrame
    from sibcl_fg.sequential import load_smooth_config
    from sibcl_fg.sequential.fixer import SatelliteFixer
    from sibcl_fg.solver.search import SearchConfig

    cfg = load_smooth_config(None, ["sample.sat_size_px=128", "sat_window_px=256",
                                    "sat_window_step_px=128"])  # fmt: skip
    frame = LocalFrame(49.0, 8.4)
    model = SimpleNamespace(cfg=SimpleNamespace(mode="search", search=SearchConfig(window_m=40)))
    with pytest.raises(ConfigError, match=r"sample\.sat_size_px: .*model\.search\.window_m"):
        SatelliteFixer(cfg, model, None, None, frame, torch.device("cpu"), {})
    model.cfg.search = SearchConfig(window_m=10)
    SatelliteFixer(cfg, model, None, None, frame, torch.device("cpu"), {})


@pytest.mark.parametrize(
    ("args", "key"),
    [
        ((256, 0, 4), "sat_window_step_px"),
        ((256, 512, 4), "sat_window_step_px"),
        ((256, 128, 0), "sat_cache_windows"),
    ],
)
def test_satellite_cache_made_directly_checks_its_grid(
    args: tuple[int, int, int], key: str
) -> None:
    """A cache made outside SmoothConfig (scripts, tests): refused, not a ZeroDivisionError at
    the first crop."""
    from sibcl_fg.sequential.satcache import SatFeatureCache

    window, step, capacity = args
    with pytest.raises(ConfigError, match=rf"^{key}: must be >= 1"):
        SatFeatureCache(None, None, window, step, torch.device("cpu"), capacity)


def test_evaluate_full_disk_leaves_a_visibly_incomplete_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ENOSPC on per_frame.csv: one OutputError naming it, no metrics.json (not even an
    earlier run's), INCOMPLETE there, and the readers refuse the folder."""
    import sibcl_fg.evaluate as ev
    from sibcl_fg.eval.per_frame import read_run

    out = tmp_path / "ev"
    out.mkdir()
    (out / "metrics.json").write_text("{}\n")  # an earlier evaluation's
    real = ev.atomic_write_text
    written: list[str] = []

    def write(path: str | Path, text: str, clean_stale: bool = False) -> Path:
        if Path(path).name == "per_frame.csv":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        written.append(Path(path).name)
        return real(path, text, clean_stale)

    monkeypatch.setattr(ev, "atomic_write_text", write)
    cfg = ev.EvalConfig()
    with pytest.raises(OutputError, match=rf"^{out}/per_frame\.csv: No space left on device"):
        ev._write_results(out, {"n_frames": 0}, [], cfg, {})
    assert not (out / "metrics.json").exists() and (out / "INCOMPLETE").is_file()
    assert written == []
    with pytest.raises(DataError, match="INCOMPLETE"):
        read_run(out)

    monkeypatch.setattr(ev, "atomic_write_text", real)
    ev._write_results(out, {"n_frames": 0}, [], cfg, {})
    names = sorted(p.name for p in out.iterdir())
    assert names == ["config.yaml", "metrics.json", "per_frame.csv"]
    assert read_run(out) == []
