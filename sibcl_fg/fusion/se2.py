"""Vectorised numpy SE(2) helpers with ``gtsam.Pose2`` semantics, for arrays (..., 3).

Poses are (east_m, north_m, yaw_rad) of the vehicle in the local ENU frame (body x forward,
y left); increments (dx_m, dy_m, dyaw_rad) are expressed in the body frame of the earlier pose.
Tangent vectors follow gtsam's Pose2 ordering (v_x, v_y, omega) with right perturbations
``X = X_hat * Exp(xi)``. No gtsam import here, so that these stay cheap to use anywhere.
"""

from __future__ import annotations

import numpy as np

_SMALL_RAD = 1e-8  # below this |omega| the series expansions are used


def wrap_rad(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def compose(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a * T_b``: apply the body-frame increment ``T_b`` to ``T_a``."""
    T_a, T_b = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    c, s = np.cos(T_a[..., 2]), np.sin(T_a[..., 2])
    x = T_a[..., 0] + c * T_b[..., 0] - s * T_b[..., 1]
    y = T_a[..., 1] + s * T_b[..., 0] + c * T_b[..., 1]
    return np.stack([x, y, wrap_rad(T_a[..., 2] + T_b[..., 2])], -1)


def between(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 * T_b``: the pose of ``T_b`` in the body frame of ``T_a``."""
    T_a, T_b = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    c, s = np.cos(T_a[..., 2]), np.sin(T_a[..., 2])
    dx, dy = T_b[..., 0] - T_a[..., 0], T_b[..., 1] - T_a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_rad(T_b[..., 2] - T_a[..., 2])], -1)


def inverse(T: np.ndarray) -> np.ndarray:
    """``T^-1``."""
    T = np.asarray(T, dtype=float)
    c, s = np.cos(T[..., 2]), np.sin(T[..., 2])
    x, y = T[..., 0], T[..., 1]
    return np.stack([-(c * x + s * y), s * x - c * y, wrap_rad(-T[..., 2])], -1)


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint matrices (..., 3, 3) of ``gtsam.Pose2.AdjointMap``: [[R, (y, -x)^T], [0, 0, 1]]."""
    T = np.asarray(T, dtype=float)
    c, s = np.cos(T[..., 2]), np.sin(T[..., 2])
    Ad = np.zeros((*T.shape[:-1], 3, 3))
    Ad[..., 0, 0], Ad[..., 0, 1], Ad[..., 0, 2] = c, -s, T[..., 1]
    Ad[..., 1, 0], Ad[..., 1, 1], Ad[..., 1, 2] = s, c, -T[..., 0]
    Ad[..., 2, 2] = 1.0
    return Ad


def _v_coeffs(omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin w / w, (1 - cos w) / w) with their series near 0."""
    small = np.abs(omega) < _SMALL_RAD
    w = np.where(small, 1.0, omega)
    a = np.where(small, 1.0 - omega**2 / 6.0, np.sin(w) / w)
    b = np.where(small, omega / 2.0, (1.0 - np.cos(w)) / w)
    return a, b


def expmap(xi: np.ndarray) -> np.ndarray:
    """``gtsam.Pose2.Expmap`` of twists (..., 3) = (v_x, v_y, omega)."""
    xi = np.asarray(xi, dtype=float)
    a, b = _v_coeffs(xi[..., 2])
    x = a * xi[..., 0] - b * xi[..., 1]
    y = b * xi[..., 0] + a * xi[..., 1]
    return np.stack([x, y, wrap_rad(xi[..., 2])], -1)


def logmap(T: np.ndarray) -> np.ndarray:
    """``gtsam.Pose2.Logmap``: the twist (..., 3) whose Expmap is ``T``."""
    T = np.asarray(T, dtype=float)
    a, b = _v_coeffs(T[..., 2])
    det = a * a + b * b  # V = [[a, -b], [b, a]] -> V^-1 = [[a, b], [-b, a]] / det
    vx = (a * T[..., 0] + b * T[..., 1]) / det
    vy = (-b * T[..., 0] + a * T[..., 1]) / det
    return np.stack([vx, vy, T[..., 2]], -1)


def scale_twist(delta: np.ndarray, ratio: np.ndarray | float) -> np.ndarray:
    """The increment of the same constant twist over ``ratio`` times the duration."""
    return expmap(logmap(delta) * np.asarray(ratio, dtype=float)[..., None])


def dead_reckon(T_start: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Chain increments (N-1, 3) from ``T_start`` (3,) into poses (N, 3), without a loop.

    The heading of pose k is the start heading plus the cumulative yaw increments; each
    translation increment is rotated by the heading of its earlier pose and summed.
    """
    T_start = np.asarray(T_start, dtype=float)
    deltas = np.asarray(deltas, dtype=float).reshape(-1, 3)
    yaw = T_start[2] + np.concatenate([[0.0], np.cumsum(deltas[:, 2])])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    d_east = c * deltas[:, 0] - s * deltas[:, 1]
    d_north = s * deltas[:, 0] + c * deltas[:, 1]
    east = T_start[0] + np.concatenate([[0.0], np.cumsum(d_east)])
    north = T_start[1] + np.concatenate([[0.0], np.cumsum(d_north)])
    return np.stack([east, north, wrap_rad(yaw)], -1)
