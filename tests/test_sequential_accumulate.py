"""Anchors from many frames: search volumes summed along the odometry
(:mod:`sibcl_fg.sequential.accumulate`) pick the true place where each frame alone prefers a
neighbouring mode of a repetitive road; the localizer keeps the anchors' volumes, sums those
of the latest frames (the odometry unbroken) and refines the best node; the volumes survive
the progress file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.fusion.se2 import between, compose
from sibcl_fg.fusion.simulate import curvy_path
from sibcl_fg.sequential.accumulate import SearchVolume, accumulate

STEP_M, YAW_STEP = 0.5, math.radians(2.5)


def _volume(centre: np.ndarray, modes: list[tuple[np.ndarray, float]], W: int = 41,
            K: int = 5) -> SearchVolume:  # fmt: skip
    """A volume centred on ``centre`` whose log-probabilities are Gaussian bumps (sigma 1 m,
    2.5 deg) of the given heights at the given poses, normalised."""
    vol = SearchVolume(np.zeros((K, W, W), np.float32), np.asarray(centre, float), STEP_M,
                       YAW_STEP)  # fmt: skip
    P = vol.poses()
    score = np.zeros(P.shape[:-1])
    for pose, height in modes:
        d2 = ((P[..., :2] - pose[:2]) ** 2).sum(-1) + (
            (np.remainder(P[..., 2] - pose[2] + np.pi, 2 * np.pi) - np.pi) / YAW_STEP
        ) ** 2
        score = np.maximum(score, height * np.exp(-0.5 * d2))
    vol.log_prob = (score - np.log(np.exp(score).sum())).astype(np.float32)
    return vol


def test_lookup_reads_the_nodes_and_the_floor_outside() -> None:
    rng = np.random.default_rng(0)
    vol = SearchVolume(rng.normal(size=(5, 9, 9)).astype(np.float32),
                       np.array([3.0, -2.0, 0.4]), 0.7, YAW_STEP)  # fmt: skip
    P = vol.poses()
    np.testing.assert_allclose(vol.lookup(P), vol.log_prob)
    # node (k, j, i) = (2, 4, 4) is the centre; one column east, one row south
    np.testing.assert_allclose(P[2, 4, 4], vol.centre)
    np.testing.assert_allclose(P[2, 4, 5, :2] - P[2, 4, 4, :2], [0.7, 0.0])
    np.testing.assert_allclose(P[2, 5, 4, :2] - P[2, 4, 4, :2], [0.0, -0.7])
    # within half a step: the same node; outside the window or the yaw bins: the floor
    np.testing.assert_allclose(vol.lookup(P[1, 3, 6] + [0.3, -0.3, 0.01]), vol.log_prob[1, 3, 6])
    far = np.array([[30.0, 0.0, 0.4], [3.0, -2.0, 0.4 + 0.5]])
    np.testing.assert_allclose(vol.lookup(far), vol.log_prob.min())
    back = SearchVolume.from_stored(vol.log_prob, vol.lattice)
    np.testing.assert_allclose(back.poses(), P)


def test_summed_volumes_find_the_place_each_frame_alone_misses() -> None:
    """A drive along a curve; each frame's search (centred on its own offset prior) prefers a
    mode 6 m ahead of or behind the truth (the side alternating), with a weaker one at the
    truth: alone each frame is 6 m off, summed along the odometry the truth wins."""
    T_gt = curvy_path(12, 0.1, speed_mps=8.0, seed=3)
    rng = np.random.default_rng(1)
    vols = []
    for k, g in enumerate(T_gt):
        ahead = compose(g, np.array([6.0 if k % 2 else -6.0, 0.0, 0.0]))
        prior = g + np.array([*rng.uniform(-3, 3, 2), rng.uniform(-0.03, 0.03)])
        vols.append(_volume(prior, [(ahead, 9.0), (g, 6.0)]))
    k = len(T_gt) - 1
    _, alone = accumulate(vols[k], [], np.zeros((0, 3)))
    assert np.hypot(*(alone - T_gt[k])[:2]) == pytest.approx(6.0, abs=0.6)
    older = list(range(k - 5, k))
    T = between(np.broadcast_to(T_gt[k], (len(older), 3)), T_gt[older])
    total, best = accumulate(vols[k], [vols[j] for j in older], T)
    assert total.shape == vols[k].log_prob.shape
    assert np.hypot(*(best - T_gt[k])[:2]) <= STEP_M
    assert abs(best[2] - T_gt[k, 2]) <= YAW_STEP
    # a wrong odometry (the older frames carried 6 m further) sums the wrong modes instead
    T_bad = T + np.array([6.0, 0.0, 0.0])
    _, off = accumulate(vols[k], [vols[j] for j in older], T_bad)
    assert np.hypot(*(off - T_gt[k])[:2]) > 2.0


def test_the_localizer_sums_the_anchor_volumes_of_the_latest_frames() -> None:
    """``_older_volumes``: the volumes kept by the latest N - 1 records, each with its pose in
    the newest frame from the odometry steps; a frame without a step ends the chain."""
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.localizer import SequentialLocalizer
    from sibcl_fg.sequential.records import FrameRecord

    T_gt = curvy_path(8, 0.1, speed_mps=8.0, seed=4)
    loc = SequentialLocalizer.__new__(SequentialLocalizer)
    loc.cfg = SmoothConfig(anchor_accumulate_frames=4)
    loc.state = P.Progress({})
    for k, g in enumerate(T_gt[:-1]):
        r = FrameRecord(k, str(k), 0.1 * k, g, np.zeros(2), 0.0)
        if k != 5:  # frame 5 kept no volume
            vol = _volume(g, [(g, 5.0)], W=11)
            r.anchor_volume, r.anchor_lattice = vol.log_prob, vol.lattice
        loc.state.records.append(r)
    loc.state.deltas = [between(T_gt[k], T_gt[k + 1]) for k in range(len(T_gt) - 1)]
    older, poses = loc._older_volumes(4)  # records 6 and 4 (5 has none), not 3
    assert len(older) == 2
    np.testing.assert_allclose(poses, between(np.broadcast_to(T_gt[7], (2, 3)), T_gt[[6, 4]]),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(older[1].centre, T_gt[4])
    loc.state.deltas[5] = None  # no step 5 -> 6: only record 6 is reachable
    older, poses = loc._older_volumes(4)
    assert len(older) == 1
    np.testing.assert_allclose(older[0].centre, T_gt[6])


def test_anchor_volumes_round_trip_the_progress_file() -> None:
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.records import FrameRecord

    recs = [FrameRecord(k, str(k), 0.1 * k, np.zeros(3), np.zeros(2), 0.0) for k in range(3)]
    vol = _volume(np.array([1.0, 2.0, 0.1]), [(np.array([1.0, 2.0, 0.1]), 4.0)], W=7, K=3)
    recs[1].anchor_volume, recs[1].anchor_lattice = vol.log_prob, vol.lattice
    recs[1].anchor_accumulated = 2
    back = P._unpack_records(P._pack_records(recs))
    assert [r.anchor_volume.size for r in back] == [0, vol.log_prob.size, 0]
    np.testing.assert_array_equal(back[1].anchor_volume, vol.log_prob)
    np.testing.assert_array_equal(back[1].anchor_lattice, vol.lattice)
    assert back[1].anchor_accumulated == 2 and np.isnan(back[0].anchor_lattice).all()
    # records without any volume pack and unpack too
    plain = P._unpack_records(P._pack_records(recs[:1]))
    assert plain[0].anchor_volume.size == 0


def test_a_run_with_accumulated_anchors(synth_root: Path, tmp_path: Path) -> None:
    """The closed loop with anchors on every frame summed over 3 frames: frames 1.. keep their
    volumes and count the ones summed; frame 0's is its own fix's search. (A killed run
    resumes to the same result: tests/test_sequential_resume.py.)"""
    import torch

    from sibcl_fg.models import ModelConfig, SIBCLModel
    from sibcl_fg.sequential import SequentialLocalizer, load_smooth_config
    from sibcl_fg.solver.lm import SolverConfig

    raw = synth_root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    drive = sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]
    torch.manual_seed(0)
    model = SIBCLModel(ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=3)))
    model.eval()
    small = ["sample.image_size=[208,64]", "sample.n_points=300", "sample.sat_size_px=128",
             "sat_window_px=256", "sat_window_step_px=128", "progress=false",
             "anchor_warmup_frames=10"]  # fmt: skip
    cfg = load_smooth_config(None, [*small, "anchor_accumulate_frames=3"], root=str(synth_root),
                             drive=drive, mode="offline")  # fmt: skip
    loc = SequentialLocalizer(cfg, model=model)
    loc.run(tmp_path / "acc")
    recs = loc.state.records
    kept = [r.anchor_volume.size > 0 for r in recs]
    assert all(kept)
    assert recs[0].anchor_accumulated == 0
    assert [r.anchor_accumulated for r in recs[1:3]] == [2, 3]
    assert all(r.anchor_accumulated == 3 for r in recs[3:])
    assert all(np.isfinite(r.anchor).all() for r in recs)
    # off: no volume kept
    cfg0 = load_smooth_config(None, small, root=str(synth_root), drive=drive, mode="offline")
    loc0 = SequentialLocalizer(cfg0, model=model)
    loc0.run(tmp_path / "plain")
    assert all(r.anchor_volume.size == 0 and r.anchor_accumulated == 0
               for r in loc0.state.records)  # fmt: skip
