"""Fixed input standardisation x ↦ (x − loc) / scale, with statistics taken from demonstrations.

Safety Gymnasium observations mix lidar in [0, 1] with accelerometer readings of std ≈ 9 and
constant entries (std 0); MLPs train much better on standardised inputs. The statistics live in
buffers, so they travel with ``state_dict`` and apply identically to demonstrations, online
transitions and the apprentice at test time.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["InputStandardizer", "STD_FLOOR"]

#: Entries whose standard deviation is below this are only centred (scale 1), not divided.
STD_FLOOR = 1e-6


class InputStandardizer(nn.Module):
    """``[*B, F] → [*B, F]``: (x − loc) / scale with fixed ``loc`` / ``scale`` buffers ``[F]``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.modules import InputStandardizer
        >>> x = torch.tensor([[1.0, 10.0, 5.0], [3.0, 30.0, 5.0]])
        >>> norm = InputStandardizer.from_data(x)            # the third entry is constant: centred only
        >>> norm.loc, norm.scale
        (tensor([ 2., 20.,  5.]), tensor([ 1.4142, 14.1421,  1.0000]))
        >>> norm(x)
        tensor([[-0.7071, -0.7071,  0.0000],
                [ 0.7071,  0.7071,  0.0000]])
    """

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor):
        super().__init__()
        loc, scale = torch.as_tensor(loc, dtype=torch.float32), torch.as_tensor(scale, dtype=torch.float32)
        if loc.ndim != 1 or loc.shape != scale.shape:
            raise ValueError(f"loc and scale must be 1-D of the same size, got {tuple(loc.shape)} and {tuple(scale.shape)}")
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all()):
            raise ValueError("loc and scale must be finite")
        if (scale <= 0).any():
            raise ValueError(f"scale must be positive; entries {torch.nonzero(scale <= 0).flatten().tolist()} are not")
        self.register_buffer("loc", loc)
        self.register_buffer("scale", scale)

    @classmethod
    def from_data(cls, x: torch.Tensor) -> InputStandardizer:
        """Statistics of ``x [N, F]`` (N ≥ 2); entries with std < ``STD_FLOOR`` get scale 1."""
        x = torch.as_tensor(x).reshape(-1, x.shape[-1]).double()
        if x.shape[0] < 2:
            raise ValueError(f"need at least 2 rows to standardise, got {x.shape[0]}")
        if not torch.isfinite(x).all():
            raise ValueError("cannot standardise data that contains NaN or inf")
        std = x.std(0)
        return cls(x.mean(0).float(), torch.where(std < STD_FLOOR, torch.ones_like(std), std).float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.loc.shape[0]:
            raise ValueError(f"InputStandardizer expects last dim {self.loc.shape[0]}, got {tuple(x.shape)}")
        return (x - self.loc.to(x.dtype)) / self.scale.to(x.dtype)

    def extra_repr(self) -> str:
        return f"features={self.loc.shape[0]}"
