"""Search volumes of several frames summed: a fix from many frames' evidence at once.

One frame's exhaustive search (:mod:`sibcl_fg.solver.search`) gives log-probabilities over a
lattice of poses around its prior. Along a repetitive road one frame rarely tells the true
place from its neighbours metres along the road; frames tens of metres apart see different
things. As in OrienterNet's sequential localization, the log-probabilities of the frames are
summed for one pose of the newest frame carried to each older frame by the odometry:

    L(P) = sum_j log p_j(P o T_newest->j),

``T_newest->j`` the odometry's pose of frame j in the newest frame. The argmax of ``L`` over
the newest frame's lattice is the accumulated fix (a lattice node: the caller refines it).
A pose carried outside an older frame's window scores that volume's lowest log-probability
(its window holds the truth: that frame's prior box is no wider than its window).

Volumes are stored as :class:`SearchVolume` (numpy, the drive's local frame); everything is
vectorised over the lattice (no per-node Python loop).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sibcl_fg.fusion.se2 import compose, wrap_rad

LATTICE_FIELDS = ("east_m", "north_m", "yaw_rad", "step_m", "yaw_step_rad")
"""The lattice of a stored volume (``FrameRecord.anchor_lattice``): its centre node (the
search's prior, drive's local frame), the spacing of the nodes and of the yaw bins."""


@dataclass
class SearchVolume:
    """One frame's search: ``log_prob`` (K, W, W) over yaw bins k (offsets symmetric around
    the centre's yaw, ``yaw_step_rad`` apart), rows j (``step_m`` south per row) and columns i
    (``step_m`` east per column), centred on ``centre`` (east m, north m, yaw rad)."""

    log_prob: np.ndarray
    centre: np.ndarray
    step_m: float
    yaw_step_rad: float

    @property
    def lattice(self) -> np.ndarray:
        """(5,) the lattice as :data:`LATTICE_FIELDS` (stored with the record)."""
        return np.array([*self.centre, self.step_m, self.yaw_step_rad], np.float64)

    @classmethod
    def from_stored(cls, log_prob: np.ndarray, lattice: np.ndarray) -> SearchVolume:
        """The volume of a record's ``anchor_volume`` and ``anchor_lattice``."""
        lat = np.asarray(lattice, np.float64)
        return cls(np.asarray(log_prob), lat[:3].copy(), float(lat[3]), float(lat[4]))

    def poses(self) -> np.ndarray:
        """(K, W, W, 3) the pose of every node (east, north, yaw)."""
        K, W, _ = self.log_prob.shape
        R, Ky = W // 2, K // 2
        d = np.arange(W, dtype=np.float64) - R
        yaw = self.centre[2] + (np.arange(K, dtype=np.float64) - Ky) * self.yaw_step_rad
        east = np.broadcast_to(self.centre[0] + d[None, None, :] * self.step_m, (K, W, W))
        north = np.broadcast_to(self.centre[1] - d[None, :, None] * self.step_m, (K, W, W))
        return np.stack([east, north, np.broadcast_to(yaw[:, None, None], (K, W, W))], -1)

    def lookup(self, poses: np.ndarray) -> np.ndarray:
        """Log-probabilities (...) at the nearest node of poses (..., 3); the volume's lowest
        where a pose falls outside it (or where the volume is not finite)."""
        K, W, _ = self.log_prob.shape
        R, Ky = W // 2, K // 2
        i = np.rint((poses[..., 0] - self.centre[0]) / self.step_m) + R
        j = np.rint(-(poses[..., 1] - self.centre[1]) / self.step_m) + R
        if K > 1 and self.yaw_step_rad > 0:
            k = np.rint(wrap_rad(poses[..., 2] - self.centre[2]) / self.yaw_step_rad) + Ky
        else:
            k = np.zeros(poses.shape[:-1])
        inside = (i >= 0) & (i < W) & (j >= 0) & (j < W) & (k >= 0) & (k < K)
        finite = self.log_prob[np.isfinite(self.log_prob)]
        floor = float(finite.min()) if finite.size else -math.inf
        vol = np.where(np.isfinite(self.log_prob), self.log_prob, floor)
        ii, jj, kk = (np.where(inside, x, 0).astype(np.int64) for x in (i, j, k))
        return np.where(inside, vol[kk, jj, ii], floor)


def accumulate(
    newest: SearchVolume, older: Sequence[SearchVolume], T_newest_to_older: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The summed log-probabilities (K, W, W) on ``newest``'s lattice and their best node's
    pose (3,); ``T_newest_to_older`` (M, 3): the odometry's pose of each older frame in the
    newest frame (``between(odom_newest, odom_j)``)."""
    P = newest.poses()
    total = np.where(np.isfinite(newest.log_prob), newest.log_prob, -np.inf).astype(np.float64)
    T = np.asarray(T_newest_to_older, np.float64).reshape(-1, 3)
    for vol, T_j in zip(older, T, strict=True):
        moved = compose(P, np.broadcast_to(T_j, P.shape))
        total = total + vol.lookup(moved)
    flat = int(np.argmax(np.where(np.isfinite(total), total, -np.inf)))
    k, j, i = np.unravel_index(flat, total.shape)
    best = P[k, j, i].copy()
    best[2] = float(wrap_rad(np.array(best[2])))
    return total, best


__all__ = ["LATTICE_FIELDS", "SearchVolume", "accumulate"]
