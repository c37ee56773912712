"""The TensorWrapper base: batch layout, indexing, stacking and conversions, once for all."""

import numpy as np
import pytest
import torch

from sibcl_fg.geometry import Camera, MapPose, Pose, SatelliteProjection, TensorWrapper


class Pair(TensorWrapper):
    """A minimal subclass: two parameters per element."""

    param_dim = 2

    @property
    def first(self) -> torch.Tensor:
        return self.data[..., 0]


class Named(Pair):
    def _repr_unbatched(self) -> str:
        return f"Named({self.first.item():g})"


SUBCLASSES = [Pose, MapPose, Camera, SatelliteProjection, Pair]


def _batch(cls: type[TensorWrapper], shape: tuple[int, ...] = (4, 3)) -> TensorWrapper:
    g = torch.Generator().manual_seed(3)
    return cls(torch.rand(*shape, cls.param_dim, generator=g, dtype=torch.float64) + 1)


@pytest.mark.parametrize("cls", SUBCLASSES)
def test_layout_and_conversions(cls):
    w = _batch(cls)
    assert isinstance(w, TensorWrapper) and type(w) is cls
    assert w.shape == (4, 3) and w.data.shape == (4, 3, cls.param_dim)
    assert w.dtype == torch.float64 and w.device == torch.device("cpu")
    assert len(w) == 4
    f = w.float()
    assert type(f) is cls and f.dtype == torch.float32 and f.double().dtype == torch.float64
    assert w.to(torch.float32).dtype == torch.float32 and w.to("cpu").device.type == "cpu"
    assert cls.__name__ in repr(w) and "shape=(4, 3)" in repr(w)


@pytest.mark.parametrize("cls", SUBCLASSES)
def test_indexing_keeps_the_parameter_dim(cls):
    w = _batch(cls)
    assert type(w[1]) is cls and w[1].shape == (3,)
    assert w[1, 2].shape == () and w[-1, ::2].shape == (2,)
    assert w[..., 1].shape == (4,) and w[..., 1, None].shape == (4, 1)
    torch.testing.assert_close(w[..., 1].data, w.data[:, 1])
    assert w[torch.tensor([True, False, True, False])].shape == (2, 3)
    assert w[torch.tensor([3, 0])].shape == (2, 3)
    assert [x.shape for x in w] == [(3,)] * 4  # iteration follows the first batch dim
    with pytest.raises(IndexError):
        w[4]
    single = w[0, 0]
    with pytest.raises(TypeError, match=f"unbatched {cls.__name__}"):
        len(single)
    with pytest.raises(IndexError, match=f"unbatched {cls.__name__}"):
        single[0]


@pytest.mark.parametrize("cls", SUBCLASSES)
def test_stack(cls):
    w = _batch(cls)
    s = cls.stack([w[0], w[2], w[3]])
    assert type(s) is cls and s.shape == (3, 3)
    torch.testing.assert_close(s.data, w.data[[0, 2, 3]])
    last = cls.stack([w[0], w[1]], dim=-1)
    assert last.shape == (3, 2)
    torch.testing.assert_close(last.data, w.data[:2].transpose(0, 1))
    assert cls.stack([w[0, 0], w[1, 1]]).shape == (2,)


@pytest.mark.parametrize("cls", SUBCLASSES)
def test_detach_and_gradients(cls):
    data = _batch(cls).data.clone().requires_grad_(True)
    w = cls(data)
    w[1:3].data.sum().backward()  # indexing stays in the autograd graph
    assert data.grad[1:3].eq(1).all() and data.grad[0].eq(0).all()
    d = w.detach()
    assert type(d) is cls and not d.data.requires_grad
    torch.testing.assert_close(d.data, data.detach())


def test_construction_checks_the_parameter_dim():
    assert Pair([1, 2]).dtype == torch.get_default_dtype()  # integers become floats
    assert Pair(np.zeros((3, 2), dtype=np.float64)).dtype == torch.float64
    assert Pair(torch.zeros(2, dtype=torch.float16)).dtype == torch.float16
    for bad in (torch.zeros(3), torch.zeros(2, 3), torch.tensor(1.0)):
        with pytest.raises(ValueError, match=r"Pair data must have shape \(\.\.\., 2\)"):
            Pair(bad)
    with pytest.raises(ValueError, match=r"Camera data must have shape \(\.\.\., 6\)"):
        Camera(torch.zeros(4, 5))


def test_numpy_and_repr():
    w = Pair([[1.0, 2.0], [3.0, 4.0]])
    a = w.numpy()
    assert isinstance(a, np.ndarray) and a.shape == (2, 2)
    np.testing.assert_array_equal(a, [[1, 2], [3, 4]])
    assert repr(w[0]) == f"Pair(shape=(), dtype={w.dtype}, device=cpu)"
    assert repr(Named([[5.0, 0.0]])[0]) == "Named(5)"
    assert repr(Named([[5.0, 0.0]])).startswith("Named(shape=(1,)")
    # Pose.numpy keeps its own meaning (homogeneous matrices).
    assert Pose.identity(2).numpy().shape == (2, 4, 4)
