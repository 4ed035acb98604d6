"""Min-max normalisation of observations and actions to [-1, 1].

A dimension whose data is constant (``max - min < eps``) has no range to map: it is sent to 0 by
``normalize`` and back to its constant value by ``unnormalize`` (the scale is replaced by 1, the offset by the
constant), so there is never a division by zero and the round trip is exact on the data.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MinMaxNormalizer", "AffineMap"]


class AffineMap:
    """A fixed per-feature affine map ``data = normalised * scale + offset`` (scale, offset: (F,)).

    What :meth:`MinMaxNormalizer.frozen` returns for the samplers' hot path: the statistics do not change while
    sampling, so the map is computed once.
    """

    def __init__(self, scale: torch.Tensor, offset: torch.Tensor):
        self.scale, self.offset = scale, offset

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., F) data units -> (..., F) normalised."""
        return (x - self.offset) / self.scale

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """(..., F) normalised -> (..., F) data units (differentiable; the guidance cost's input)."""
        return y * self.scale + self.offset

    def unnormalize_out(self, y: torch.Tensor) -> torch.Tensor:
        """Like :meth:`unnormalize`, fused (``addcmul``; may differ from it in the last bit): executed actions."""
        return torch.addcmul(self.offset, y, self.scale)


class MinMaxNormalizer(nn.Module):
    """Affine map of each feature to [-1, 1] from the data's per-dimension min and max.

    Buffers (saved in checkpoints): ``low`` (F,), ``high`` (F,), in the data's own units.
    """

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        if dim < 1:
            raise ValueError(f"normaliser dim must be >= 1, got {dim}")
        self.eps = eps
        self.register_buffer("low", -torch.ones(dim))
        self.register_buffer("high", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> MinMaxNormalizer:
        """data: (..., F) in data units; sets low/high to its per-feature min/max."""
        flat = torch.as_tensor(data, dtype=torch.float32).reshape(-1, self.low.numel())
        if not torch.isfinite(flat).all():
            raise ValueError("normaliser fit data contains NaN or inf")
        self.low.copy_(flat.min(0).values)
        self.high.copy_(flat.max(0).values)
        return self

    def affine(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(scale, offset), each (F,): ``data = normalised * scale + offset`` (constant dims: scale 1)."""
        return self._scale_offset(self.low if like is None else like)

    def frozen(self) -> AffineMap:
        """The current statistics as an :class:`AffineMap` (a snapshot: a later ``fit`` does not change it)."""
        return AffineMap(*self.affine())

    def _scale_offset(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low, high = self.low.to(like), self.high.to(like)
        rng = high - low
        const = rng < self.eps
        scale = torch.where(const, torch.ones_like(rng), rng / 2)
        offset = torch.where(const, low, (high + low) / 2)
        return scale, offset

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., F) data units -> (..., F) normalised; constant dims map to 0."""
        scale, offset = self._scale_offset(x)
        return (x - offset) / scale

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """(..., F) normalised -> (..., F) data units."""
        scale, offset = self._scale_offset(y)
        return y * scale + offset
