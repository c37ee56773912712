"""sibcl_fg.models: GaFE (``gafe.py``, encoders in ``vgg.py``), the losses (``losses.py``) and the
SIBCL localizer (``sibcl.py``). See the module docstrings.

``ModelConfig``, ``SIBCLModel`` and ``count_parameters`` are imported on first use, so that the
feature extractor and the losses import without the solver.
"""

from __future__ import annotations

from typing import Any

from .gafe import GaFE

_LAZY = {"ModelConfig", "PointSet", "SIBCLModel", "count_parameters"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from . import sibcl

        return getattr(sibcl, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["GaFE", "ModelConfig", "PointSet", "SIBCLModel", "count_parameters"]
