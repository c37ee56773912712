"""The map-bias part of the batch graph: a 2-D offset between the satellite map and the world.

A fix measures the pose in the map's frame, T_map = M(k) * X(k), with M(k) a pure translation.
With ``N(k) = M(k)^-1`` as a ``gtsam.Pose2`` variable (yaw pinned), the fix is the built-in
``gtsam.BetweenFactorPose2(N(k), X(k), fix)``: the same residual as the plain fix prior when
the offset is zero. The offsets follow a Gaussian random walk along the drive: slow (a few mm
per metre) everywhere but at the jumps found in (fix - dead reckoning) (:func:`find_jumps`:
the edges of a misregistered region of the map), where a step may be metres; each stretch
between jumps is held at zero by a heavy-tailed prior (the map is right in general). Choosing the
jumps first keeps the graph Gaussian (no heavy-tailed walk with its local minima), and the
smoother starts from the offsets those jumps give.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .config import MapBiasConfig

PINNED_YAW_SIGMA_RAD = 1e-5
"""The offset has no rotation: its yaw is held at zero by this sigma."""


def _sigmas(s_m: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([s_m, s_m, PINNED_YAW_SIGMA_RAD]))


def bias_factors(
    cfg: MapBiasConfig, step_m: np.ndarray, jumps: np.ndarray
) -> list[gtsam.NonlinearFactor]:
    """The anchors of the offsets and their random walk N(k) -> N(k+1) (``step_m`` (N-1,) the
    distance travelled in each step, m; ``jumps``: frames k whose step from k-1 may jump)."""
    # each stretch between jumps is held at zero offset by a heavy-tailed (Cauchy) prior on its
    # middle frame: firmly where the map is right, hardly at all where a region is shifted;
    # so after a region the map's own offset is found again (a jump out is otherwise as free
    # as the jump in); one prior a stretch, not a frame, so a long region does not add up
    n = len(step_m) + 1
    edges = np.concatenate([[0], np.asarray(jumps, dtype=int), [n]])
    anchor = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(1.0), _sigmas(cfg.prior_sigma_m)
    )
    factors: list[gtsam.NonlinearFactor] = [
        gtsam.PriorFactorPose2(B(int((a + b) // 2)), gtsam.Pose2(), anchor)
        for a, b in zip(edges[:-1], edges[1:], strict=True)
        if b > a
    ]
    sigma = cfg.walk_sigma_m_per_sqrt_m * np.sqrt(np.maximum(step_m, 1e-3))
    sigma[np.asarray(jumps, dtype=int) - 1] = cfg.jump_sigma_m
    for k, s in enumerate(sigma):
        factors.append(gtsam.BetweenFactorPose2(B(k), B(k + 1), gtsam.Pose2(), _sigmas(float(s))))
    return factors


def fix_factor(k: int, T_fix: gtsam.Pose2, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """A fix of frame k measured in the map: T_fix = M(k) * X(k)."""
    return gtsam.BetweenFactorPose2(B(k), X(k), T_fix, noise)


def insert_offsets(values: gtsam.Values, offset_en_m: np.ndarray) -> None:
    """Start values of N(k) for map offsets (N, 2) (east, north; N(k) = -offset)."""
    for k, (de, dn) in enumerate(offset_en_m):
        values.insert(B(k), gtsam.Pose2(-float(de), -float(dn), 0.0))


def read_offsets(values: gtsam.Values, n: int) -> np.ndarray:
    """The map offsets (N, 2) (east, north, m) of a solution."""
    return np.array([[-values.atPose2(B(k)).x(), -values.atPose2(B(k)).y()] for k in range(n)])


def find_jumps(
    cfg: MapBiasConfig, fix_en_m: np.ndarray, reckoned_en_m: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Jumps of r = fix - dead reckoning: frames (J,) and their steps (J, 2) (east, north, m).

    Drift makes r vary slowly; a misregistered region makes it step. At every valid frame the
    median of r over the ``jump_window`` valid frames after it minus the median over those
    before it is the step there, less the mean of the steps one window before and after (a
    drift's slope). Steps longer than ``jump_min_m`` that are the largest within 1.5 windows
    (a jump leaves half-size echoes one window away) are the jumps, each at the middle of its
    plateau.
    """
    idx = np.flatnonzero(valid)
    w = cfg.jump_window
    if len(idx) < 4 * w:
        return np.zeros(0, dtype=int), np.zeros((0, 2))
    r = (fix_en_m - reckoned_en_m)[idx]
    med = np.median(np.lib.stride_tricks.sliding_window_view(r, w, axis=0), -1)  # r[i : i + w]
    diff = np.zeros((len(idx), 2))
    diff[w : len(idx) - w + 1] = med[w:] - med[: len(med) - w]
    step = np.zeros_like(diff)
    step[w:-w] = diff[w:-w] - 0.5 * (diff[: -2 * w] + diff[2 * w :])
    size = np.hypot(step[:, 0], step[:, 1])
    found: list[int] = []
    for i in np.argsort(-size):
        if size[i] < cfg.jump_min_m:
            break
        near = np.arange(max(i - w // 2, 0), min(i + w // 2 + 1, len(size)))
        centre = int(round(near[size[near] >= 0.9 * size[i]].mean()))
        if all(abs(centre - j) > 1.5 * w for j in found):
            found.append(centre)
    found.sort()
    return idx[found], step[found]


def jump_offsets(n: int, frames: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Map offsets (N, 2): the running sum of the jumps."""
    offset = np.zeros((n, 2))
    for k, s in zip(frames, steps, strict=True):
        offset[k:] += s
    return offset
