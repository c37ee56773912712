"""The batched tensor-wrapper base of the geometry classes.

A :class:`TensorWrapper` holds one tensor ``data`` of shape ``(..., n)``: the trailing dimension
holds the ``n`` parameters of one element (a pose, a camera, ...), the leading dimensions are the
batch. The base class owns everything that only depends on that layout: the batch ``shape``,
``dtype`` / ``device``, conversions (``to``, ``float``, ``double``, ``detach``), indexing and
stacking along the batch dimensions, ``len`` and ``repr``. Subclasses set :attr:`param_dim`,
add named accessors for slices of ``data`` and their own geometry.

Every operation returns a new wrapper of the same class built by ``type(self)(tensor)``, so a
subclass constructor must accept a single ``(..., param_dim)`` tensor.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch

W = TypeVar("W", bound="TensorWrapper")


def _as_float_tensor(
    x: Any, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """``torch.as_tensor`` that never yields an integer tensor (ints become the default dtype)."""
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if not (t.is_floating_point() or t.is_complex()):
        t = t.to(torch.get_default_dtype())
    return t


class TensorWrapper:
    """Batch of geometric objects stored as one ``(..., param_dim)`` tensor ``data``."""

    param_dim: ClassVar[int]
    """Size of the trailing parameter dimension; set by each subclass."""

    def __init__(self, data: Any) -> None:
        data = _as_float_tensor(data)
        n = self.param_dim
        if data.ndim == 0 or data.shape[-1] != n:
            raise ValueError(
                f"{type(self).__name__} data must have shape (..., {n}), got {tuple(data.shape)}"
            )
        self.data = data

    def _new(self: W, data: torch.Tensor) -> W:
        """A wrapper of this class around ``data`` (same parameter layout)."""
        return type(self)(data)

    # ---- batch layout ----------------------------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        """Batch shape (``data.shape`` without the parameter dimension)."""
        return self.data.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.data.dtype

    @property
    def device(self) -> torch.device:
        return self.data.device

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError(f"len() of an unbatched {type(self).__name__}")
        return self.shape[0]

    def __getitem__(self: W, index: Any) -> W:
        """Index the batch dimensions only; the parameter dimension is always kept."""
        if not self.shape:
            raise IndexError(f"cannot index an unbatched {type(self).__name__}")
        index = index if isinstance(index, tuple) else (index,)
        # The trailing slice keeps the parameter dimension even when the index holds an Ellipsis.
        return self._new(self.data[(*index, slice(None))])

    @classmethod
    def stack(cls: type[W], items: Sequence[W], dim: int = 0) -> W:
        """Stack wrappers of equal batch shape along a new batch dimension ``dim``.

        A negative ``dim`` counts from the end of the batch dimensions (``-1`` appends one).
        """
        if dim < 0:
            dim -= 1  # skip the trailing parameter dimension
        return cls(torch.stack([w.data for w in items], dim))

    # ---- conversions -----------------------------------------------------------------------
    def to(self: W, *args: Any, **kwargs: Any) -> W:
        """Same as ``torch.Tensor.to`` (dtype and/or device)."""
        return self._new(self.data.to(*args, **kwargs))

    def float(self: W) -> W:
        return self.to(torch.float32)

    def double(self: W) -> W:
        return self.to(torch.float64)

    def detach(self: W) -> W:
        return self._new(self.data.detach())

    def numpy(self) -> np.ndarray:
        """The parameters as a numpy array ``(..., param_dim)``."""
        return self.data.detach().cpu().numpy()

    def _repr_unbatched(self) -> str | None:
        """Short description of a single (unbatched) element; ``None`` for the generic repr."""
        return None

    def __repr__(self) -> str:
        if not self.shape:
            text = self._repr_unbatched()
            if text is not None:
                return text
        name = type(self).__name__
        return f"{name}(shape={tuple(self.shape)}, dtype={self.dtype}, device={self.device})"
