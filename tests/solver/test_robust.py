"""Tests for sibcl_fg.solver.robust: rho' is the derivative of rho, normalisation, errors."""

import math

import pytest
import torch

from sibcl_fg.solver.robust import (
    ROBUST_COSTS,
    ROBUST_WEIGHTS,
    barron,
    get_robust_cost,
    get_robust_weight,
)


def squared_norms() -> torch.Tensor:
    # dense on [0, 4] (unit features: ||r||^2 <= 4) plus small and large values; no kinks
    s = torch.cat([torch.linspace(0.0, 4.0, 401), torch.logspace(-8, 2, 41)])
    return s.to(torch.float64)


@pytest.mark.parametrize("name", sorted(ROBUST_COSTS))
@pytest.mark.parametrize("scale", [0.1, 0.5, 2.0])
def test_rho_prime_is_autograd_of_rho(name, scale):
    s = squared_norms()
    if name == "huber":  # not differentiable twice at the knee; keep off it
        s = s[(s - scale**2).abs() > 1e-6]
    s = s.clone().requires_grad_(True)
    rho, rho_p = ROBUST_COSTS[name](s, scale)
    (auto,) = torch.autograd.grad(rho.sum(), s)
    torch.testing.assert_close(rho_p, auto, rtol=1e-10, atol=1e-12)
    # the solver's fast weight is the same function
    torch.testing.assert_close(ROBUST_WEIGHTS[name](s.detach(), scale), rho_p.detach())


@pytest.mark.parametrize("name", sorted(ROBUST_COSTS))
def test_normalised_like_least_squares_near_zero(name):
    s = torch.tensor([0.0, 1e-8, 1e-6], dtype=torch.float64)
    rho, rho_p = ROBUST_COSTS[name](s, 0.1)
    torch.testing.assert_close(rho, s, rtol=1e-3, atol=0.0)
    torch.testing.assert_close(rho_p, torch.ones_like(s), rtol=1e-3, atol=0.0)
    big = ROBUST_COSTS[name](torch.tensor([4.0], dtype=torch.float64), 0.1)
    assert 0 < float(big[1]) < 0.1  # outliers are down-weighted
    assert float(big[0]) < 4.0


@pytest.mark.parametrize("name", sorted(ROBUST_COSTS))
def test_monotone_and_finite(name):
    s = squared_norms()
    rho, rho_p = ROBUST_COSTS[name](s, 0.1)
    assert torch.isfinite(rho).all() and torch.isfinite(rho_p).all()
    assert (torch.diff(rho[:401]) >= 0).all()
    assert ((rho_p > 0) & (rho_p <= 1)).all()
    # tiny negative round-off from the solver's Gram expansion is treated as 0
    neg = ROBUST_COSTS[name](torch.tensor([-1e-9], dtype=torch.float64), 0.1)
    assert float(neg[0]) == 0.0 and float(neg[1]) == 1.0


def test_barron_is_pixloc_scaled_alpha_zero():
    c = 0.1
    s = torch.tensor([0.0, 0.01, 0.5, 3.0], dtype=torch.float64)
    rho, rho_p = barron(s, c)
    expected = 2 * c**2 * torch.log1p(s / (2 * c**2))
    torch.testing.assert_close(rho, expected)
    torch.testing.assert_close(rho_p, 1 / (1 + s / (2 * c**2)))
    assert math.isclose(float(rho[2]), 0.02 * math.log(26.0))


def test_lookup():
    assert get_robust_cost("cauchy") is ROBUST_COSTS["cauchy"]
    custom = ROBUST_COSTS["huber"]
    assert get_robust_cost(custom) is custom
    w = get_robust_weight(lambda s, c: (s, torch.full_like(s, 0.5)))
    assert float(w(torch.tensor([1.0]), 0.1)) == 0.5
    with pytest.raises(ValueError, match="unknown robust cost"):
        get_robust_cost("tukey")
