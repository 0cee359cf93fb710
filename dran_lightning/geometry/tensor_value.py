"""Base of the geometry value types: tensors sharing one batch shape ``(...)``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import torch

T = TypeVar("T", bound="TensorValue")


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise a ValueError naming ``name`` when ``x`` has NaN or infinite entries."""
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values: {x}")


class TensorValue:
    """Tensors with a common batch shape followed by per-tensor event dimensions.

    Subclasses list ``_event_dims`` (trailing dims per tensor, in ``_tensors()`` order) and
    implement ``_tensors()`` and ``_rebuild(tensors)``; batch-shape plumbing (indexing, ``to``,
    ``stack``, ``cat``, ``unsqueeze``, ``expand``) comes from here.
    """

    __slots__ = ()
    _event_dims: tuple[int, ...] = ()

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        raise NotImplementedError

    def _rebuild(self: T, tensors: Sequence[torch.Tensor]) -> T:
        raise NotImplementedError

    def _map(self: T, fn: Callable[[torch.Tensor, int], torch.Tensor]) -> T:
        """Apply ``fn(tensor, event_ndim)`` to every tensor."""
        return self._rebuild([fn(x, n) for x, n in zip(self._tensors(), self._event_dims)])

    @staticmethod
    def _dim(dim: int, event_ndim: int) -> int:
        """Tensor dimension of batch dimension ``dim`` (negative counts from the batch end)."""
        return dim if dim >= 0 else dim - event_ndim

    @classmethod
    def stack(cls: type[T], values: Sequence[T], dim: int = 0) -> T:
        """Stack values of equal batch shape along a new batch dimension ``dim``."""
        columns = zip(*(v._tensors() for v in values))
        return values[0]._rebuild(
            [torch.stack(c, cls._dim(dim, n)) for c, n in zip(columns, cls._event_dims)]
        )

    @classmethod
    def cat(cls: type[T], values: Sequence[T], dim: int = 0) -> T:
        """Concatenate values along the existing batch dimension ``dim``."""
        columns = zip(*(v._tensors() for v in values))
        return values[0]._rebuild(
            [torch.cat(c, cls._dim(dim, n)) for c, n in zip(columns, cls._event_dims)]
        )

    @property
    def shape(self) -> torch.Size:
        x, n = self._tensors()[0], self._event_dims[0]
        return x.shape[: x.ndim - n]

    @property
    def device(self) -> torch.device:
        return self._tensors()[0].device

    @property
    def dtype(self) -> torch.dtype:
        return self._tensors()[0].dtype

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError(f"len() of an unbatched {type(self).__name__}")
        return self.shape[0]

    def __getitem__(self: T, index) -> T:
        index = index if isinstance(index, tuple) else (index,)
        if not any(i is Ellipsis for i in index):
            index = (*index, Ellipsis)
        return self._map(lambda x, n: x[(*index, *[slice(None)] * n)])

    def to(self: T, *args, **kwargs) -> T:
        return self._map(lambda x, n: x.to(*args, **kwargs))

    def float(self: T) -> T:
        return self.to(torch.float32)

    def double(self: T) -> T:
        return self.to(torch.float64)

    def detach(self: T) -> T:
        return self._map(lambda x, n: x.detach())

    def unsqueeze(self: T, dim: int) -> T:
        return self._map(lambda x, n: x.unsqueeze(self._dim(dim, n)))

    def expand(self: T, *batch_shape: int) -> T:
        return self._map(lambda x, n: x.expand(*batch_shape, *x.shape[x.ndim - n :]))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(shape={tuple(self.shape)}, dtype={self.dtype})"
