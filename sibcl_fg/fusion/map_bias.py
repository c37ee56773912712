"""The map-bias part of the batch graph: a 2-D offset between the satellite map and the world.

A fix measures the pose in the map's frame, T_map = M(k) * X(k), with M(k) a pure translation.
With ``N(k) = M(k)^-1`` as a ``gtsam.Pose2`` variable (yaw pinned), the fix is the built-in
``gtsam.BetweenFactorPose2(N(k), X(k), fix)``: the same residual as the plain fix prior when
the offset is zero. The offsets follow a Gaussian random walk along the drive: slow (a few mm
per metre) everywhere but at the jumps found in (fix - dead reckoning) (:func:`find_jumps`:
the edges of a misregistered region of the map, kept only where a step is taken back later:
a region is closed), where a step may be metres; each stretch
between jumps is held at zero by a heavy-tailed prior (the map is right in general). Choosing the
jumps first keeps the graph Gaussian (no heavy-tailed walk with its local minima), and the
smoother starts from the offsets those jumps give.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .config import MapBiasConfig

log = logging.getLogger(__name__)

PINNED_YAW_SIGMA_RAD = 1e-5
"""The offset has no rotation: its yaw is held at zero by this sigma."""


def _sigmas(s_m: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([s_m, s_m, PINNED_YAW_SIGMA_RAD]))


def bias_factors(
    cfg: MapBiasConfig,
    step_m: np.ndarray,
    jumps: np.ndarray,
    offset0: np.ndarray | None = None,
) -> list[gtsam.NonlinearFactor]:
    """The anchors of the offsets and their random walk N(k) -> N(k+1) (``step_m`` (N-1,) the
    distance travelled in each step, m; ``jumps``: frames k whose step from k-1 may jump;
    ``offset0`` (N, 2): the offsets the jumps give, whose near-zero stretches between two
    regions are held firmly like the first and the last)."""
    # each stretch between jumps is held at zero offset by a heavy-tailed (Cauchy) prior on its
    # middle frame: firmly where the map is right, hardly at all where a region is shifted;
    # so after a region the map's own offset is found again (a jump out is otherwise as free
    # as the jump in); one prior a stretch, not a frame, so a long region does not add up
    n = len(step_m) + 1
    edges = np.concatenate([[0], np.asarray(jumps, dtype=int), [n]])
    anchor = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(1.0), _sigmas(cfg.prior_sigma_m)
    )
    # the first and the last stretch lie outside every region (a kept jump is a closed
    # region's, entered and left within the drive): held at zero firmly, or the odometry's
    # error across a region leaks into the offset after it
    firm = _sigmas(cfg.prior_sigma_m)
    spans = [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]
    outside = [i in (0, len(spans) - 1) for i in range(len(spans))]
    if offset0 is not None:
        level = [float(np.hypot(*np.median(offset0[a:b], 0))) for a, b in spans]
        outside = [o or v < 0.5 * cfg.jump_min_m for o, v in zip(outside, level, strict=True)]
    factors: list[gtsam.NonlinearFactor] = [
        gtsam.PriorFactorPose2(B(int((a + b) // 2)), gtsam.Pose2(), firm if out else anchor)
        for (a, b), out in zip(spans, outside, strict=True)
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
    cfg: MapBiasConfig,
    fix_en_m: np.ndarray,
    reckoned_en_m: np.ndarray,
    valid: np.ndarray,
    travelled_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Jumps of r = fix - dead reckoning: frames (J,) and their steps (J, 2) (east, north, m);
    ``travelled_m`` (N,): the distance driven up to each frame (the drift allowed in a
    region's closure; None: none).

    Drift makes r vary slowly; a misregistered region makes it step. At every valid frame the
    median of r over the ``jump_window`` valid frames after it minus the median over those
    before it is the step there, less the mean of the steps one window before and after (a
    drift's slope). Steps longer than ``jump_min_m`` and ``jump_z`` times their noise
    (:func:`step_sigma_m`: noisy fixes hide a map's metres) that are the largest within 1.5 windows
    (a jump leaves half-size echoes one window away) are the jumps, each at the middle of its
    plateau; steps over ``jump_max_m`` are left out. A jump must also part two stretches whose
    levels (medians, :func:`plateau_levels`) differ by ``jump_min_m``, and only the jumps of
    closed regions are kept (:func:`closed_regions`).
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
    min_m = max(cfg.jump_min_m, cfg.jump_z * step_sigma_m(r, w))
    found: list[int] = []
    for i in np.argsort(-size):
        if size[i] < min_m:
            break
        near = np.arange(max(i - w // 2, 0), min(i + w // 2 + 1, len(size)))
        centre = int(round(near[size[near] >= 0.9 * size[i]].mean()))
        if all(abs(centre - j) > 1.5 * w for j in found):
            found.append(centre)
    found.sort()
    big = [i for i in found if size[i] > cfg.jump_max_m]
    if big:
        log.info(
            "map bias: steps at frames %s are over %.1f m: repeated structure (the "
            "hypotheses' business), not the map",
            idx[big].tolist(),
            cfg.jump_max_m,
        )
        found = [i for i in found if size[i] <= cfg.jump_max_m]
    # a step between two windows must also part two plateaus: the level of a stretch between
    # jumps (its median) differs by jump_min_m from its neighbours', else the jump is noise
    # or a few frames' wrong fixes (the weakest goes first, the levels are taken again)
    # (or half that, when the medians of at most 3 windows either side differ by jump_min_m:
    # a long stretch's median reads the drift too, which can hide a region's edge)
    while found:
        levels = plateau_levels(r, found, w // 2)
        rise = np.hypot(*np.diff(levels, axis=0).T)
        near = np.hypot(*near_steps(r, found, w // 2, 3 * w).T)
        rise = np.where((near >= cfg.jump_min_m) & (rise >= 0.5 * cfg.jump_min_m),
                        np.maximum(rise, near), rise)  # fmt: skip
        if rise.min() >= cfg.jump_min_m:
            break
        log.debug("map bias: the step at frame %d parts no plateaus (%.2f m)",
                  idx[found[int(np.argmin(rise))]], rise.min())  # fmt: skip
        del found[int(np.argmin(rise))]
    if not found:
        return np.zeros(0, dtype=int), np.zeros((0, 2))
    # closed by the steps next to the jumps (a drift's slope taken out) or by the stretches'
    # levels (a region's edge smeared over more frames than the margin spoils the first)
    at_m = np.zeros(len(found)) if travelled_m is None else np.asarray(travelled_m)[idx[found]]
    closed = closed_regions(step[found], cfg, at_m)
    plateau = np.diff(levels, axis=0)
    real = np.hypot(*plateau.T) >= cfg.jump_min_m  # the stretches' medians close only real steps
    for i, j in closed_runs(plateau, cfg, at_m):
        if real[i : j + 1].all():
            closed[i : j + 1] = True
    if not closed.all():
        log.info(
            "map bias: steps at frames %s are not closed by a step back; taken for the "
            "odometry or a fix changing mode, not the map",
            idx[found][~closed].tolist(),
        )
    kept = np.asarray(found, dtype=int)[closed]
    return idx[kept], step[kept]


def step_sigma_m(r: np.ndarray, w: int) -> float:
    """The noise (m, per axis) of a step measured in r (M, 2) with windows of ``w`` frames: the
    fixes' scatter from the frame-to-frame differences (robust: 1.4826 MAD / sqrt 2), through a
    window's median (1.2533 / sqrt w), a difference of two and the drift's correction
    (sqrt 3 over both)."""
    d = np.diff(r, axis=0)
    if len(d) < 2:
        return 0.0
    mad = np.median(np.abs(d - np.median(d, 0)), 0)
    sigma_r = 1.4826 * float(np.sqrt(np.mean(mad**2))) / np.sqrt(2.0)
    return 1.2533 * sigma_r * float(np.sqrt(3.0 / w))


def near_steps(r: np.ndarray, cuts: list[int], margin: int, reach: int) -> np.ndarray:
    """The step (J, 2) at each of the ``cuts`` (sorted positions in r (M, 2)) between the
    medians of at most ``reach`` samples either side, ``margin`` samples next to the cut and
    to the neighbouring cuts left out."""
    edges = [0, *cuts, len(r)]
    out = []
    for k, c in enumerate(cuts):
        lo = max(edges[k] + (margin if k else 0), c - margin - reach)
        hi = min(edges[k + 2] - (margin if k + 2 < len(edges) - 1 else 0), c + margin + reach)
        left = r[lo : c - margin] if c - margin - lo >= 3 else r[lo:c]
        right = r[c + margin : hi] if hi - c - margin >= 3 else r[c:hi]
        out.append(np.median(right, 0) - np.median(left, 0))
    return np.asarray(out).reshape(-1, 2)


def plateau_levels(r: np.ndarray, cuts: list[int], margin: int) -> np.ndarray:
    """The median (S, 2) of r (M, 2) over each stretch between the ``cuts`` (sorted positions
    in r), ``margin`` samples either side of a cut left out (a jump is smeared over a few
    frames: the search sees a region's edge before the vehicle reaches it)."""
    edges = [0, *cuts, len(r)]
    levels = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        lo = a + margin if a > 0 else a
        hi = b - margin if b < len(r) else b
        levels.append(np.median(r[lo:hi] if hi - lo >= 3 else r[a:b], 0))
    return np.asarray(levels)


def closed_regions(
    steps: np.ndarray, cfg: MapBiasConfig, at_m: np.ndarray | None = None
) -> np.ndarray:
    """Which of the jumps (J, 2), in drive order, bound a closed region (J,) bool.

    A misregistered region of the map shifts the fixes on entering it and shifts them back on
    leaving: a run of consecutive jumps whose steps sum to within ``jump_close_m`` of zero,
    plus ``jump_close_per_m`` of the distance driven between its first and last jump (``at_m``
    (J,), m: where each jump is, None: no drift allowed; dead reckoning drifts meanwhile), at
    most ``jump_close_max_m``, the run no longer than ``region_max_m`` (a region is local). A
    step that nothing takes back is something else: dead reckoning that jumped (an odometry
    glitch stays in it for the rest of the drive) or fixes that locked onto another mode of
    the search (a wrong start). The earliest closing run from each jump is taken.
    """
    keep = np.zeros(len(np.reshape(steps, (-1, 2))), bool)
    for i, j in closed_runs(steps, cfg, at_m):
        keep[i : j + 1] = True
    return keep


def closed_runs(
    steps: np.ndarray, cfg: MapBiasConfig, at_m: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """The runs (first, last jump) of :func:`closed_regions` (same arguments)."""
    steps = np.reshape(steps, (-1, 2))
    at_m = np.zeros(len(steps)) if at_m is None else np.asarray(at_m, dtype=float)
    runs: list[tuple[int, int]] = []
    i = 0
    while i < len(steps):
        total = np.cumsum(steps[i:], 0)
        span_m = at_m[i + 1 :] - at_m[i]
        tol = np.minimum(cfg.jump_close_m + cfg.jump_close_per_m * span_m, cfg.jump_close_max_m)
        back = np.flatnonzero((np.hypot(total[1:, 0], total[1:, 1]) <= tol)
                              & (span_m <= cfg.region_max_m))  # fmt: skip
        if len(back):
            j = i + 1 + int(back[0])
            runs.append((i, j))
            i = j + 1
        else:
            i += 1
    return runs


def jump_offsets(n: int, frames: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Map offsets (N, 2): the running sum of the jumps."""
    offset = np.zeros((n, 2))
    for k, s in zip(frames, steps, strict=True):
        offset[k:] += s
    return offset


def offset_regions(
    offset_en_m: np.ndarray, min_m: float = 0.5
) -> list[tuple[int, int, np.ndarray]]:
    """The stretches of frames whose map offset (N, 2) is at least ``min_m`` long: (first,
    last frame, median offset (2,) east, north m) each, in drive order (the regions of the
    map the batch found shifted)."""
    off = np.asarray(offset_en_m, dtype=float).reshape(-1, 2)
    on = np.hypot(off[:, 0], off[:, 1]) >= min_m
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(int), [0]])))
    starts, ends = edges[::2], edges[1::2]
    return [(int(a), int(b - 1), np.median(off[a:b], 0)) for a, b in zip(starts, ends, strict=True)]
