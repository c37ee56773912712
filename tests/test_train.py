"""Training: outputs, JSON-lines log, checkpoints, exact resume, skipped steps, the time limit,
configs, 2-process torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from sibcl_fg.checkpoint import load_checkpoint
from sibcl_fg.config import ConfigError, from_dict, load_config, to_dict
from sibcl_fg.errors import CheckpointError

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- shared world
@pytest.fixture(scope="session")
def world_root(synth_root: Path) -> Path:
    """The session's small synthetic world (``tests/conftest.py``)."""
    return synth_root


# --------------------------------------------------------------------------- stand-in model
class StandIn(torch.nn.Module):
    """A tiny model with SIBCLModel's interface: the pose is the prior plus a correction
    computed from both images; the loss is the squared pose error."""

    def __init__(self, cfg=None) -> None:
        super().__init__()
        self.cfg = cfg
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=4)
        self.head = torch.nn.Linear(8, 3)

    def forward(self, batch):
        t0 = time.perf_counter()
        g = self.conv(batch.image).mean((2, 3))
        s = self.conv(batch.satellite).mean((2, 3))
        delta = self.head(torch.cat([g, s], -1))
        pose = batch.pose_init.data + delta
        n = pose.shape[0]
        ms = (time.perf_counter() - t0) * 1e3
        return {
            "pose": pose,
            "failed": torch.zeros(n, dtype=torch.bool),
            "covariance": torch.eye(3).expand(n, 3, 3) * 0.01,
            "timing": {"gafe_ms": ms, "lm_ms": 0.5 * ms},
        }

    def loss(self, batch, pred):
        d = pred["pose"] - batch.pose_gt.data
        yaw = torch.atan2(torch.sin(d[..., 2]), torch.cos(d[..., 2]))
        rprb = d[..., :2].square().sum(-1).mean()
        pab = yaw.square().mean()
        return {"total": rprb + pab, "rprb": rprb, "pab": pab, "beta": torch.tensor(0.0)}


def _cfg(root: Path, **top):
    from sibcl_fg.train import TrainConfig

    data = {
        "root": str(root),
        "train_split": "train",
        "val_split": "test1",
        "layout": "tiles",
        "sample": {"image_size": [96, 32], "sat_size_px": 64, "n_points": 64},
    }
    base = {"data": data, "batch_size": 2, "log_every": 1, "val_every": 2,
            "checkpoint_every": 2, "val_max_frames": 2, "optim": {"lr": 1e-3},
            "device": "cpu"}  # fmt: skip
    base.update(top)
    return from_dict(TrainConfig, base)


def _log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# --------------------------------------------------------------------------- tests
def test_configs_load():
    from sibcl_fg.train import TrainConfig

    for name in ("sibcl_light", "sibcl_vgg16"):
        cfg = load_config(TrainConfig, REPO / "configs" / f"{name}.yaml")
        assert cfg.batch_size == 3
        assert cfg.data.sample.n_points == 5000
    light = load_config(TrainConfig, REPO / "configs" / "sibcl_light.yaml")
    vgg = load_config(TrainConfig, REPO / "configs" / "sibcl_vgg16.yaml")
    assert light.model.encoder == "light" and vgg.model.encoder == "vgg16"
    assert light.data.sample.image_size == (624, 192) and light.data.sample.sat_size_px == 512
    assert vgg.data.sample.sat_size_px == 1280 and vgg.optim.lr == 1e-5
    over = load_config(TrainConfig, REPO / "configs" / "sibcl_light.yaml",
                       ["max_steps=7", "optim.lr=0.001", "model.solver.iterations=3"])  # fmt: skip
    assert over.max_steps == 7 and over.optim.lr == 1e-3 and over.model.solver.iterations == 3


def test_train_outputs_and_exact_resume(world_root, tmp_path):
    from sibcl_fg.train import TrainConfig, train

    # uninterrupted: 5 steps (train split: 5 frames, batch 2 -> 3 batches an epoch)
    full = train(_cfg(world_root, max_steps=5), tmp_path / "full", model_factory=StandIn,
                 progress=False)  # fmt: skip
    assert full["step"] == 5 and full["stopped"] == "max_steps"

    # interrupted after 2 steps (mid-epoch), then resumed to 5
    out = tmp_path / "run"
    first = train(_cfg(world_root, max_steps=2), out, model_factory=StandIn, progress=False)
    assert first["step"] == 2
    for name in ("last.pt", "best.pt", "log.jsonl", "config.yaml"):
        assert (out / name).is_file(), name
    cfg_back = load_config(TrainConfig, out / "config.yaml")
    assert to_dict(cfg_back) == to_dict(_cfg(world_root, max_steps=2))
    lines = _log(out / "log.jsonl")
    train_lines = [e for e in lines if e["kind"] == "train"]
    assert [e["step"] for e in train_lines] == [1, 2]
    for e in train_lines:
        assert {"step", "epoch", "loss", "rprb", "pab", "beta", "lr", "time"} <= set(e)
        assert e["lr"] == pytest.approx(1e-3)
    val = [e for e in lines if e["kind"] == "val"]
    assert val and val[0]["val"]["n_frames"] == 2
    by_drive = val[0]["val_by_drive"]  # the same frames, per drive
    assert sum(d["n_frames"] for d in by_drive.values()) == 2
    if len(by_drive) == 1:
        (d,) = by_drive.values()
        assert d["lateral_m"] == pytest.approx(val[0]["val"]["lateral"]["median"], abs=1e-9)
    ck = load_checkpoint(out / "last.pt")
    assert (ck["step"], ck["epoch"], ck["batch_in_epoch"]) == (2, 0, 2)
    assert ck["train_config"]["data"]["sample"]["n_points"] == 64

    resumed = train(_cfg(world_root, max_steps=5), out, resume=True, model_factory=StandIn,
                    progress=False)  # fmt: skip
    assert resumed["step"] == 5
    steps = [e["step"] for e in _log(out / "log.jsonl") if e["kind"] == "train"]
    assert steps == [1, 2, 3, 4, 5]
    a = load_checkpoint(tmp_path / "full" / "last.pt")
    b = load_checkpoint(out / "last.pt")
    assert (b["step"], b["epoch"]) == (a["step"], a["epoch"]) == (5, 1)
    for k, v in a["model"].items():
        assert torch.equal(b["model"][k], v), f"resumed weights differ from uninterrupted: {k}"
    with pytest.raises(CheckpointError, match="last.pt not found"):
        train(_cfg(world_root, max_steps=1), tmp_path / "none", resume=True,
              model_factory=StandIn, progress=False)  # fmt: skip


def test_resume_changed_config_keeps_steps(world_root, tmp_path):
    from sibcl_fg.train import train

    cfg = _cfg(world_root, max_steps=1, val_every=0, data={**to_dict(_cfg(world_root).data),
               "val_split": None})  # fmt: skip
    train(cfg, tmp_path, model_factory=StandIn, progress=False)
    assert not (tmp_path / "best.pt").exists()  # no validation split, no best model
    # the step budget may change on a resume; the batch size and the learning rate only with
    # --force, named in the error otherwise (and the forced learning rate takes effect)
    changed = replace(cfg, max_steps=2, batch_size=1, optim=replace(cfg.optim, lr=5e-4))
    with pytest.raises(ConfigError, match=r"batch_size: 2 -> 1; optim.lr: 0.001 -> 0.0005 .*force"):
        train(changed, tmp_path, resume=True, model_factory=StandIn, progress=False)
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 1  # nothing was written
    more = train(changed, tmp_path, resume=True, force=True, model_factory=StandIn,
                 progress=False)  # fmt: skip
    assert more["step"] == 2
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == 5e-4
    more = train(replace(cfg, max_steps=3, batch_size=1, optim=replace(cfg.optim, lr=5e-4)),
                 tmp_path, resume=True, model_factory=StandIn, progress=False)  # fmt: skip
    assert more["step"] == 3  # the budget alone: no --force


def test_validation_sample_sizes_and_rescore_on_resume(world_root, tmp_path):
    from sibcl_fg.train import train
    from sibcl_fg.training.config import split_dataset_config

    cfg = _cfg(world_root, max_steps=2)
    # data.val_sample: the validation split's own sizes; training keeps its own
    val_cfg = replace(cfg, max_steps=4, data=replace(cfg.data, val_sample={"n_points": 48}),
                      val_solver_iterations=7)  # fmt: skip
    assert split_dataset_config(val_cfg.data, "test1", False)["sample"].n_points == 48
    assert split_dataset_config(val_cfg.data, "train", True)["sample"].n_points == 64
    for bad, msg in (
        ({"n_pts": 5}, r"data\.val_sample: unknown config key"),
        ({"n_points": 0}, r"val_sample\.n_points: must be >= 1"),
        ({"crop_jitter_m": 1.0}, r"val_sample\.crop_jitter_m: set data\.val_crop"),
    ):
        with pytest.raises(ConfigError, match=msg):
            from_dict(type(cfg), {**to_dict(cfg), "data": {**to_dict(cfg.data), "val_sample": bad}})

    full = tmp_path / "full"
    train(_cfg(world_root, max_steps=4), full, model_factory=StandIn, progress=False)
    out = tmp_path / "run"
    train(cfg, out, model_factory=StandIn, progress=False)
    assert load_checkpoint(out / "best.pt")["step"] == 2
    # another validation is a config change (--force); best.pt is scored again under it
    with pytest.raises(ConfigError, match=r"data.val_sample.n_points: None -> 48"):
        train(val_cfg, out, resume=True, model_factory=StandIn, progress=False)
    train(val_cfg, out, resume=True, force=True, model_factory=StandIn, progress=False)
    lines = _log(out / "log.jsonl")
    rescore = [e for e in lines if e["kind"] == "val_rescore"]
    assert len(rescore) == 1 and rescore[0]["best_step"] == 2 and rescore[0]["step"] == 2
    assert rescore[0]["protocol"]["n_points"] == 48 and rescore[0]["val"]["n_frames"] == 2
    vals = [e for e in lines if e["kind"] == "val"]
    assert [e["protocol"]["n_points"] for e in vals] == [64, 48]
    its = [e["protocol"]["solver_iterations"] for e in vals]
    assert (
        its == [cfg.model.solver.iterations, 7] and rescore[0]["protocol"]["solver_iterations"] == 7
    )
    # the new scores are compared with best.pt's new one, not with the old score
    assert vals[1]["improved"] == (vals[1]["score"] < rescore[0]["score"])
    # and the rescore drew no random number the training would have drawn
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(out / "last.pt")
    for k, v in a["model"].items():
        assert torch.equal(b["model"][k], v), f"weights differ after a rescore: {k}"


class NonFiniteOnce(StandIn):
    """StandIn whose second training loss is infinite: that step's update must be skipped."""

    def __init__(self, cfg=None) -> None:
        super().__init__(cfg)
        self.calls = 0

    def loss(self, batch, pred):
        out = super().loss(batch, pred)
        self.calls += self.training
        if self.training and self.calls == 2:
            out["total"] = out["total"] * float("inf")
        return out


def test_trainer_skips_a_non_finite_step(world_root, tmp_path):
    from sibcl_fg.runtime import DistContext
    from sibcl_fg.training import Trainer

    no_val = {**to_dict(_cfg(world_root).data), "val_split": None}
    one = _cfg(world_root, max_steps=1, data=no_val)
    Trainer(one, tmp_path / "one", DistContext(), model_factory=StandIn, progress=False).fit()
    two = replace(one, max_steps=2)
    trainer = Trainer(two, tmp_path / "two", DistContext(), model_factory=NonFiniteOnce,
                      progress=False)  # fmt: skip
    res = trainer.fit()
    assert res["step"] == trainer.step == 2 and trainer.skipped == 1
    lines = [e for e in _log(tmp_path / "two" / "log.jsonl") if e["kind"] == "train"]
    assert [e["skipped"] for e in lines] == [0, 1]
    a = load_checkpoint(tmp_path / "one" / "last.pt")
    b = load_checkpoint(tmp_path / "two" / "last.pt")
    for k, v in a["model"].items():  # the skipped step left the weights as step 1 made them
        assert torch.equal(b["model"][k], v), k


class CountsForwards(StandIn):
    """StandIn with a floating-point buffer that counts the training forwards (as BatchNorm's
    running statistics change in training forwards only)."""

    def __init__(self, cfg=None) -> None:
        super().__init__(cfg)
        self.register_buffer("seen", torch.zeros(()))

    def forward(self, batch):
        if self.training:
            self.seen += 1
        return super().forward(batch)


def test_ema_weights_are_validated_saved_and_resumed(world_root, tmp_path):
    from sibcl_fg.train import train
    from sibcl_fg.training.trainer import seed_everything

    def cfg(steps: int, decay: float):
        c = _cfg(world_root, max_steps=steps, checkpoint_every=1)
        return replace(c, optim=replace(c.optim, ema_decay=decay))

    with pytest.raises(ConfigError, match=r"ema_decay: must be >= 0 and < 1"):
        cfg(1, 1.0)
    # the trained weights after 0, 1, 2 steps, from a run without the average
    plain = tmp_path / "plain"
    train(cfg(1, 0.0), plain, model_factory=StandIn, progress=False)
    w1 = load_checkpoint(plain / "last.pt")["model"]
    assert "ema" not in load_checkpoint(plain / "last.pt")["extra"]
    train(cfg(2, 0.0), plain, resume=True, model_factory=StandIn, progress=False)
    w2 = load_checkpoint(plain / "last.pt")["model"]
    seed_everything(0)  # the trainer builds its model right after seeding with cfg.seed
    w0 = StandIn().state_dict()
    want = {k: 0.25 * (w0[k] + w1[k]) + 0.5 * w2[k] for k in w0}  # d = 0.5, two updates

    ema = tmp_path / "ema"
    train(cfg(1, 0.5), ema, model_factory=StandIn, progress=False)
    train(cfg(2, 0.5), ema, resume=True, model_factory=StandIn, progress=False)  # resumed
    last = load_checkpoint(ema / "last.pt")
    for k, v in w2.items():  # the average leaves the training as it was
        assert torch.equal(last["model"][k], v), k
        torch.testing.assert_close(last["extra"]["ema"][k], want[k])
        assert not torch.allclose(want[k], v)  # the test can tell the two apart
    vals = [e for e in _log(ema / "log.jsonl") if e["kind"] == "val"]
    assert [(e["step"], e["protocol"]["weights"]) for e in vals] == [(1, "ema"), (2, "ema")]
    best = load_checkpoint(ema / "best.pt")  # the average of the best validation's step
    assert best["extra"]["weights"] == "ema"
    at = {1: {k: 0.5 * (w0[k] + w1[k]) for k in w0}, 2: want}[best["step"]]
    for k in want:
        torch.testing.assert_close(best["model"][k], at[k])
    # floating-point buffers (BatchNorm's running statistics) are averaged as well
    train(cfg(2, 0.5), tmp_path / "buf", model_factory=CountsForwards, progress=False)
    ck = load_checkpoint(tmp_path / "buf" / "last.pt")
    assert float(ck["model"]["seen"]) == 2.0  # two training forwards
    assert float(ck["extra"]["ema"]["seen"]) == pytest.approx(0.5 * (0.5 * 0 + 0.5 * 1) + 0.5 * 2)
    # switching the average on at a resume (a config change: --force) starts it there
    train(cfg(2, 0.0), tmp_path / "late", model_factory=StandIn, progress=False)
    with pytest.raises(ConfigError, match=r"optim.ema_decay: 0.0 -> 0.5"):
        train(cfg(3, 0.5), tmp_path / "late", resume=True, model_factory=StandIn,
              progress=False)  # fmt: skip
    train(cfg(3, 0.5), tmp_path / "late", resume=True, force=True, model_factory=StandIn,
          progress=False)  # fmt: skip
    late = load_checkpoint(tmp_path / "late" / "last.pt")
    for k, v in late["model"].items():
        torch.testing.assert_close(late["extra"]["ema"][k], 0.5 * (w2[k] + v))


def test_max_time_stops_cleanly_and_resumes(world_root, tmp_path):
    from sibcl_fg.train import train

    cfg = _cfg(world_root, max_steps=3, max_time_s=1e-9, val_every=0)  # s: out of time at once
    res = train(cfg, tmp_path, model_factory=StandIn, progress=False)
    assert (res["stopped"], res["step"]) == ("max_time", 1)
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 1
    assert [e["kind"] for e in _log(tmp_path / "log.jsonl")] == ["train"]  # no validation
    res = train(replace(cfg, max_time_s=None), tmp_path, resume=True, model_factory=StandIn,
                progress=False)  # fmt: skip
    assert (res["stopped"], res["step"]) == ("max_steps", 3)


def _torchrun(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--standalone", "-m", "sibcl_fg.cli", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=REPO)  # fmt: skip


TINY = [
    "model.channels=[8, 8, 4]",
    "model.solver.iterations=2",
    "data.sample.image_size=[128, 48]",
    "data.sample.sat_size_px=128",  # ~25 m: with a +-3 m prior the points stay on the crop
    "data.sample.n_points=128",
    "data.sample.init.lateral_m=3",
    "data.sample.init.longitudinal_m=3",
    "data.sample.init.yaw_deg=10",
    "data.layout=tiles",
    "data.val_split=test1",
    "val_max_frames=2",
    "batch_size=1",
    "num_workers=0",
    "log_every=1",
    "checkpoint_every=1",
    "device=cpu",
]


@pytest.mark.slow
def test_torchrun_two_processes_cli(world_root, tmp_path):
    """2 CPU processes (gloo, DistributedDataParallel) through the CLI, then a resume."""
    out = tmp_path / "ddp"
    res = _torchrun("train", "--config", str(REPO / "configs" / "sibcl_light.yaml"),
                    "--out", str(out), f"data.root={world_root}", "max_steps=2", *TINY)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for name in ("last.pt", "log.jsonl", "config.yaml"):
        assert (out / name).is_file(), name
    ck = load_checkpoint(out / "last.pt")
    assert ck["step"] == 2 and ck["world_size"] == 2 and len(ck["rng"]) == 2
    lines = [e for e in _log(out / "log.jsonl") if e["kind"] == "train"]
    assert [e["step"] for e in lines] == [1, 2]  # rank 0 alone writes
    assert all(e["loss"] > 0 and e["grad_norm"] > 0 for e in lines)  # real gradients flowed
    assert (out / "best.pt").is_file()  # validation ran on both ranks' shards
    # resume (2 processes again, config taken from OUT/config.yaml) continues the step count
    res = _torchrun("train", "--out", str(out), "--resume", "max_steps=3")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert load_checkpoint(out / "last.pt")["step"] == 3
    steps = [e["step"] for e in _log(out / "log.jsonl") if e["kind"] == "train"]
    assert steps == [1, 2, 3]


def test_drive_medians_split_the_validation_by_drive():
    from sibcl_fg.training.validation import drive_medians, position_median

    def rec(drive, lat, lon, yaw):
        return {"frame_id": f"2030_01_01/{drive}/image_02/data/0000000001.png",
                "lateral_m": lat, "longitudinal_m": lon, "yaw_deg": yaw}  # fmt: skip

    recs = [rec("a", 0.1, -0.2, 1.0), rec("a", -0.3, 0.4, -2.0), rec("a", 0.2, 9.0, 0.5),
            rec("b", 3.0, 4.0, 0.1), rec("b", float("nan"), 0.0, 0.1)]  # fmt: skip
    out = drive_medians(recs)
    assert list(out) == ["2030_01_01/a", "2030_01_01/b"]
    a, b = out["2030_01_01/a"], out["2030_01_01/b"]
    assert a["n_frames"] == 3 and b["n_frames"] == 2
    assert a["lateral_m"] == pytest.approx(0.2) and a["longitudinal_m"] == pytest.approx(0.4)
    assert a["yaw_deg"] == pytest.approx(1.0) and a["lost_pct"] == pytest.approx(100 / 3)
    assert a["position_m"] == pytest.approx(position_median(recs[:3]))
    # a non-finite error counts as lost, as in the pooled score
    assert b["position_m"] == float("inf") and b["lost_pct"] == 50.0


def test_worst_drive_score_is_the_largest_drive_median():
    """``best_metric: worst_drive_position_m``: a drive that gets worse is not hidden by the
    pooled median of the others."""
    from sibcl_fg.training.validation import position_median, validation_score

    def rec(drive, lon):
        return {"frame_id": f"2030_01_01/{drive}/image_02/data/0000000001.png",
                "lateral_m": 0.0, "longitudinal_m": lon, "yaw_deg": 0.0, "loss": lon}  # fmt: skip

    good = [rec("a", 0.1)] * 4 + [rec("b", 0.2)] * 4 + [rec("c", 0.5)] * 2
    worse_c = [rec("a", 0.05)] * 4 + [rec("b", 0.15)] * 4 + [rec("c", 0.9)] * 2
    # the pooled median improves although drive c got worse ...
    assert position_median(worse_c) < position_median(good)
    # ... the worst drive's median does not
    assert validation_score(good, "worst_drive_position_m") == pytest.approx(0.5)
    assert validation_score(worse_c, "worst_drive_position_m") == pytest.approx(0.9)
    assert validation_score([], "worst_drive_position_m") == float("inf")
    assert validation_score(good, "position_median_m") == pytest.approx(0.2)
    # a metric the trainer does not know is refused in one line naming the key
    from sibcl_fg.config import ConfigError, load_config
    from sibcl_fg.training.config import TrainConfig

    with pytest.raises(ConfigError, match=r"best_metric: expected one of .*worst_drive"):
        load_config(TrainConfig, None, ["best_metric=worst_town"])


def test_validation_solver_iterations_are_set_and_restored():
    from sibcl_fg.solver.lm import LMSolver, SolverConfig
    from sibcl_fg.training.validation import solver_iterations

    class Holder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.solver = LMSolver(SolverConfig(iterations=5))

    m = Holder()
    with solver_iterations(m, 20):
        assert m.solver.cfg.iterations == 20
    assert m.solver.cfg.iterations == 5
    with pytest.raises(RuntimeError), solver_iterations(m, 3):
        assert m.solver.cfg.iterations == 3
        raise RuntimeError("boom")
    assert m.solver.cfg.iterations == 5
    with solver_iterations(m, None):  # None: as configured
        assert m.solver.cfg.iterations == 5
    with pytest.raises(ConfigError, match=r"val_solver_iterations: must be >= 1"):
        from sibcl_fg.training.config import TrainConfig

        TrainConfig(val_solver_iterations=0)
