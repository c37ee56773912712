"""The numpy SE(2) helpers agree with gtsam.Pose2."""

from __future__ import annotations

import gtsam
import numpy as np

from sibcl_fg.fusion.se2 import (
    adjoint,
    between,
    compose,
    dead_reckon,
    expmap,
    inverse,
    logmap,
    scale_twist,
    wrap_rad,
)


def as_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n)], -1)


def test_group_operations_match_gtsam():
    rng = np.random.default_rng(0)
    A, B = poses(rng, 20), poses(rng, 20)
    for a, b, ab, a_b, ai, ad in zip(
        A, B, compose(A, B), between(A, B), inverse(A), adjoint(A), strict=True
    ):
        ga, gb = gtsam.Pose2(*a), gtsam.Pose2(*b)
        np.testing.assert_allclose(ab, as_array(ga.compose(gb)), atol=1e-9)
        np.testing.assert_allclose(a_b, as_array(ga.between(gb)), atol=1e-9)
        np.testing.assert_allclose(ai, as_array(ga.inverse()), atol=1e-9)
        np.testing.assert_allclose(ad, ga.AdjointMap(), atol=1e-9)


def test_exp_log_match_gtsam_and_invert():
    rng = np.random.default_rng(1)
    xi = np.concatenate([poses(rng, 10) * [0.2, 0.2, 0.9], [[1.0, 0.1, 1e-12], [0, 0, 0]]])
    for v, T in zip(xi, expmap(xi), strict=True):
        np.testing.assert_allclose(T, as_array(gtsam.Pose2.Expmap(v)), atol=1e-9)
    np.testing.assert_allclose(logmap(expmap(xi)), xi, atol=1e-9)


def test_scale_twist_is_constant_velocity_on_an_arc():
    # half a quarter circle twice = a quarter circle of radius 10 m
    step = expmap(np.array([10 * np.pi / 4, 0.0, np.pi / 4]))
    np.testing.assert_allclose(scale_twist(step, 2.0), [10.0, 10.0, np.pi / 2], atol=1e-9)


def test_dead_reckon_matches_sequential_composition():
    rng = np.random.default_rng(2)
    deltas = np.stack([rng.uniform(0, 2, 50), rng.normal(0, 0.1, 50), rng.normal(0, 0.2, 50)], -1)
    start = np.array([3.0, -1.0, 2.5])
    expect = [start]
    for d in deltas:
        expect.append(compose(expect[-1], d))
    out = dead_reckon(start, deltas)
    np.testing.assert_allclose(out[:, :2], np.array(expect)[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_rad(out[:, 2] - np.array(expect)[:, 2]), 0.0, atol=1e-9)
