"""Robust costs of the LM solver (paper eqs. 7 and 10: ``W = diag(w rho')``, ``Dis = sum w rho``).

Every cost takes the *squared* residual norm ``s = ||r||^2 >= 0`` (any shape) and a scale ``c``
(a float, in the units of ``r``: feature distance for the solver) and returns
``(rho(s), rho'(s))`` with ``rho' = d rho / d s``. All are normalised so that ``rho(s) ~ s`` and
``rho'(s) ~ 1`` for ``s << c^2`` (a least-squares cost near the optimum).

* ``barron``: Barron's general loss with ``alpha = 0`` in PixLoc's scaling (the public SIBCL
  code uses PixLoc's ``scaled_barron(0, 0.1)``): ``rho(s) = 2 c^2 log(1 + s / (2 c^2))``,
  ``rho'(s) = 1 / (1 + s / (2 c^2))``. (Barron's paper writes the ``alpha = 0`` case on the
  un-squared residual as ``log(0.5 (x / c)^2 + 1)``; ours is ``2 c^2`` times that.)
* ``cauchy``: ``rho(s) = c^2 log(1 + s / c^2)``, ``rho'(s) = 1 / (1 + s / c^2)``.
* ``huber``: ``rho(s) = s`` for ``s <= c^2``, else ``2 c sqrt(s) - c^2``;
  ``rho'(s) = 1`` resp. ``c / sqrt(s)`` (continuous value and first derivative at ``c^2``).

The functions are differentiable (training backprops through ``rho'`` into the Hessian) and
finite for ``s >= 0``; a negative ``s`` (round-off) is treated as 0.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

RobustCost = Callable[[torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


def barron(s: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Barron alpha = 0 (PixLoc scaling): ``2 c^2 log(1 + s / 2c^2)`` and its derivative."""
    c2x2 = 2.0 * float(scale) ** 2
    z = s.clamp(min=0.0) / c2x2
    return c2x2 * torch.log1p(z), 1.0 / (1.0 + z)


def cauchy(s: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Cauchy (Lorentzian): ``c^2 log(1 + s / c^2)`` and its derivative."""
    c2 = float(scale) ** 2
    z = s.clamp(min=0.0) / c2
    return c2 * torch.log1p(z), 1.0 / (1.0 + z)


def huber(s: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber on the residual norm: quadratic up to ``c``, linear beyond."""
    c = float(scale)
    s = s.clamp(min=0.0)
    inlier = s <= c * c
    root = torch.sqrt(torch.where(inlier, torch.full_like(s, c * c), s))  # > 0, safe gradient
    rho = torch.where(inlier, s, 2.0 * c * root - c * c)
    rho_prime = torch.where(inlier, torch.ones_like(s), c / root)
    return rho, rho_prime


ROBUST_COSTS: dict[str, RobustCost] = {"barron": barron, "cauchy": cauchy, "huber": huber}


# rho' alone, with as few tensor ops as possible (the solver's inner loop; s >= -tiny)
def _barron_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    return torch.reciprocal(s * (0.5 / float(scale) ** 2) + 1.0)


def _cauchy_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    return torch.reciprocal(s * (1.0 / float(scale) ** 2) + 1.0)


def _huber_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    c = float(scale)
    return c * torch.rsqrt(s.clamp(min=c * c))


ROBUST_WEIGHTS: dict[str, Callable[[torch.Tensor, float], torch.Tensor]] = {
    "barron": _barron_weight,
    "cauchy": _cauchy_weight,
    "huber": _huber_weight,
}


def get_robust_cost(robust: str | RobustCost) -> RobustCost:
    """A cost by name (``ROBUST_COSTS``) or a callable passed through; clear error otherwise."""
    if callable(robust):
        return robust
    try:
        return ROBUST_COSTS[robust]
    except KeyError:
        raise ValueError(
            f"unknown robust cost {robust!r}; choose one of {sorted(ROBUST_COSTS)}"
        ) from None


def get_robust_weight(robust: str | RobustCost) -> Callable[[torch.Tensor, float], torch.Tensor]:
    """``s -> rho'(s)`` for a cost name (a fast path), or from a callable cost."""
    if not callable(robust) and robust in ROBUST_WEIGHTS:
        return ROBUST_WEIGHTS[robust]
    cost = get_robust_cost(robust)
    return lambda s, scale: cost(s, scale)[1]


__all__ = [
    "ROBUST_COSTS",
    "ROBUST_WEIGHTS",
    "RobustCost",
    "barron",
    "cauchy",
    "get_robust_cost",
    "get_robust_weight",
    "huber",
]
