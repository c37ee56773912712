"""The paper's per-frame figures from one model run on one sample.

* alignment (paper Fig. 4/5): the LiDAR points projected into the satellite crop at the
  initial, true and estimated poses, the three vehicle positions with their headings and the
  vehicle position after every LM iterate;
* attention (paper Fig. 3): the ground image and the satellite crop with the GaFE attention
  maps of one feature level overlaid.

:func:`frame_figure_data` runs ``model.predict`` on the sample and returns what the figures
show as plain numpy arrays; :func:`save_frame_data` / :func:`load_frame_data` keep them as
``<prefix>.npz`` so that ``sibcl-fg plot`` redraws the figures without the model;
:func:`draw_frame_figures` draws them; :func:`frame_figures` does all three.

Satellite pixels: (u right, v down), (0, 0) the centre of the crop's top-left pixel
(``sibcl_fg.geometry.satellite``); poses (east, north, yaw) are in the crop's local frame, yaw
0 = east, counter-clockwise (the crop is north up).
"""

from __future__ import annotations

import io
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.io import atomic_write_bytes

log = logging.getLogger(__name__)

POSE_NAMES: tuple[str, ...] = ("initial", "true", "estimated")
"""The poses of the alignment figure, in the order of ``vehicle_uv`` / ``yaw_rad``."""


def _uint8_hwc(chw: Any) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    a = np.asarray(chw.detach().cpu().float().numpy() if hasattr(chw, "detach") else chw)
    return np.clip(np.rint(a.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)


def _attention(a: Any, size_hw: tuple[int, int], stride: int) -> np.ndarray:
    """(B, 1, h, w) attention of the first batch element as (h, w) float16, cropped to the
    image (the model pads a satellite crop to a multiple of the coarsest stride)."""
    m = a[0, 0].detach().cpu().float().numpy()
    h = max(1, math.ceil(size_hw[0] / stride))
    w = max(1, math.ceil(size_hw[1] / stride))
    return m[:h, :w].astype(np.float16)


def frame_figure_data(model: Any, sample: Any) -> dict[str, np.ndarray]:
    """Run ``model.predict`` on one (un-batched) sample; the arrays the figures need.

    Keys: ``key`` (the frame key), ``sat_image`` (S, S, 3) and ``ground_image`` (H, W, 3)
    uint8; ``uv_<pose>`` (N, 2) the valid LiDAR points in crop pixels at each pose of
    :data:`POSE_NAMES`; ``vehicle_uv`` (3, 2) and ``yaw_rad`` (3,) of those poses;
    ``iterates_uv`` (T + 1, 2) the vehicle from the initial pose through every LM iterate;
    ``sat_attention_<i>`` / ``grd_attention_<i>`` (h, w) float16 per level ``i`` (coarse to
    fine) and ``strides``; ``failed`` (bool); ``errors`` (2, 3): lateral m, longitudinal m,
    yaw deg of the initial (row 0) and estimated (row 1) camera poses (as ``evaluate``).
    """
    import torch

    from sibcl_fg.data.sample import collate_samples
    from sibcl_fg.eval.metrics import frame_errors
    from sibcl_fg.geometry.satellite import body_to_sat_uv

    try:
        device = next(model.parameters()).device
    except (StopIteration, AttributeError):
        device = torch.device("cpu")
    batch = collate_samples([sample]).to(device)
    pred = model.predict(batch)

    proj = batch.sat_proj
    pts = pred["points_level"][0:1]  # (1, N, 3)
    mask = pred["points_mask"][0].bool()
    pose_est = pred["pose"][0:1].detach().to(pts.dtype)
    poses = {
        "initial": batch.pose_init.data[0:1].to(pts.dtype),
        "true": batch.pose_gt.data[0:1].to(pts.dtype),
        "estimated": pose_est,
    }
    out: dict[str, np.ndarray] = {"key": np.asarray(str(sample.ids.get("key", "")))}
    origin = torch.zeros(1, 1, 3, dtype=pts.dtype, device=pts.device)
    vehicle, yaw = [], []
    for name in POSE_NAMES:
        p = poses[name]
        uv = body_to_sat_uv(pts, p, proj)[0][mask]
        out[f"uv_{name}"] = uv.detach().cpu().double().numpy().astype(np.float32)
        vehicle.append(body_to_sat_uv(origin, p, proj)[0, 0].detach().cpu().double().numpy())
        yaw.append(float(p[0, 2]))
    out["vehicle_uv"] = np.stack(vehicle)
    out["yaw_rad"] = np.asarray(yaw)
    its = [poses["initial"]] + [t[0:1].detach().to(pts.dtype) for t in pred.get("iterates") or []]
    out["iterates_uv"] = np.stack(
        [body_to_sat_uv(origin, p, proj)[0, 0].detach().cpu().double().numpy() for p in its]
    )
    out["sat_image"] = _uint8_hwc(batch.satellite[0])
    out["ground_image"] = _uint8_hwc(batch.image[0])
    strides = [int(s) for s in model.cfg.strides]
    out["strides"] = np.asarray(strides)
    sat_hw = tuple(out["sat_image"].shape[:2])
    grd_hw = tuple(out["ground_image"].shape[:2])
    feats = zip(pred["features"]["sat"], pred["features"]["grd"], strides, strict=True)
    for i, ((_, a_s), (_, a_g), s) in enumerate(feats):
        out[f"sat_attention_{i}"] = _attention(a_s, sat_hw, s)
        out[f"grd_attention_{i}"] = _attention(a_g, grd_hw, s)
    out["failed"] = np.asarray(bool(pred["failed"][0]))
    e_init = frame_errors(batch, batch.pose_init.data)
    e_est = frame_errors(batch, pred["pose"].detach())
    out["errors"] = np.array(
        [[e[k][0] for k in ("lateral", "longitudinal", "yaw_deg")] for e in (e_init, e_est)]
    )
    return out


def save_frame_data(data: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write :func:`frame_figure_data`'s arrays as a compressed ``.npz`` (atomically)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **data)
    return atomic_write_bytes(path, buf.getvalue())


def load_frame_data(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a ``.npz`` written by :func:`save_frame_data`."""
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _level_index(data: dict[str, np.ndarray], level: int) -> int:
    n = len(np.asarray(data["strides"]).reshape(-1))
    if not -n <= level < n:
        raise ValueError(f"attention level {level}: the data has {n} levels")
    return level % n


def draw_frame_figures(
    data: dict[str, np.ndarray],
    out_dir: str | Path,
    prefix: str,
    attention_level: int = -1,
    dpi: float = 110,
) -> list[Path]:
    """``<prefix>_alignment.png`` and ``<prefix>_attention.png`` (level ``attention_level``,
    default the finest) from :func:`frame_figure_data`'s arrays; returns their paths."""
    from sibcl_fg.eval.plots import plot_attention, plot_frame_alignment

    out_dir = Path(out_dir)
    key = str(data["key"])
    err = np.asarray(data["errors"], np.float64)
    failed = " (solver failed)" if bool(data["failed"]) else ""
    title = "\n".join([
        key,
        f"initial: lat {err[0, 0]:+.2f} m, lon {err[0, 1]:+.2f} m, yaw {err[0, 2]:+.1f} deg",
        f"estimate: lat {err[1, 0]:+.2f} m, lon {err[1, 1]:+.2f} m, yaw {err[1, 2]:+.1f} deg"
        + failed,
    ])  # fmt: skip
    vehicle = np.asarray(data["vehicle_uv"], np.float64)
    yaw = np.asarray(data["yaw_rad"], np.float64)
    paths = [
        plot_frame_alignment(
            out_dir / f"{prefix}_alignment.png",
            data["sat_image"],
            {name: data[f"uv_{name}"] for name in POSE_NAMES},
            {name: vehicle[i] for i, name in enumerate(POSE_NAMES)},
            iterates_uv=data["iterates_uv"],
            title=title,
            vehicle_yaw_rad={name: float(yaw[i]) for i, name in enumerate(POSE_NAMES)},
            dpi=dpi,
        )
    ]
    i = _level_index(data, attention_level)
    stride = int(np.asarray(data["strides"]).reshape(-1)[i])
    paths.append(
        plot_attention(
            out_dir / f"{prefix}_attention.png",
            data["ground_image"],
            np.asarray(data[f"grd_attention_{i}"], np.float32),
            data["sat_image"],
            np.asarray(data[f"sat_attention_{i}"], np.float32),
            title=f"{key}: GaFE attention, level {i} (stride {stride})",
            dpi=dpi,
        )
    )
    return paths


def frame_figures(
    model: Any,
    sample: Any,
    out_dir: str | Path,
    prefix: str,
    attention_level: int = -1,
    dpi: float = 110,
) -> list[Path]:
    """Run the model on ``sample`` and write ``<prefix>_alignment.png`` (paper Fig. 4/5),
    ``<prefix>_attention.png`` (Fig. 3) and the figures' data ``<prefix>.npz`` into
    ``out_dir``; returns the two PNG paths."""
    data = frame_figure_data(model, sample)
    save_frame_data(data, Path(out_dir) / f"{prefix}.npz")
    return draw_frame_figures(data, out_dir, prefix, attention_level, dpi)


__all__ = [
    "POSE_NAMES",
    "draw_frame_figures",
    "frame_figure_data",
    "frame_figures",
    "load_frame_data",
    "save_frame_data",
]
