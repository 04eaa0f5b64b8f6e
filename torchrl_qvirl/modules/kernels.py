"""Kernels turning Q-value embeddings into correlations (Eq. 3)."""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["RBFKernel"]


class RBFKernel(nn.Module):
    """Radial-basis-function kernel k(e, e') = exp(-||e - e'||² / (2 ℓ²)), the paper's default.

    Any module with the same call signature ``kernel(x1 [..., N, E], x2 [..., M, E]) -> [..., N, M]``
    (values in [0, 1], ones on the diagonal of ``kernel(x, x)``) can be used instead.

    Args:
        lengthscale: ℓ > 0.
        learnable: make log ℓ a trainable parameter.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.modules import RBFKernel
        >>> kernel = RBFKernel(lengthscale=1.0)
        >>> e = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])   # three embeddings [N=3, E=2]
        >>> kernel(e, e)                                              # exp(-d^2 / 2): ones on the diagonal
        tensor([[1.0000, 0.6065, 0.1353],
                [0.6065, 1.0000, 0.0821],
                [0.1353, 0.0821, 1.0000]])
        >>> RBFKernel(2.0, learnable=True).log_lengthscale.requires_grad
        True
    """

    def __init__(self, lengthscale: float = 1.0, learnable: bool = False):
        super().__init__()
        if lengthscale <= 0:
            raise ValueError(f"lengthscale must be positive, got {lengthscale}")
        log_ls = torch.tensor(math.log(lengthscale))
        if learnable:
            self.log_lengthscale = nn.Parameter(log_ls)
        else:
            self.register_buffer("log_lengthscale", log_ls)

    @property
    def lengthscale(self) -> torch.Tensor:
        return self.log_lengthscale.exp()

    def forward(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        if x1.shape[-1] != x2.shape[-1]:
            raise ValueError(f"embedding sizes differ: {x1.shape[-1]} vs {x2.shape[-1]}")
        # ||x1 - x2||² from the difference (not the expanded form) so k(x, x) = 1 exactly.
        sq_dist = (x1.unsqueeze(-2) - x2.unsqueeze(-3)).pow(2).sum(-1)
        return torch.exp(-0.5 * sq_dist / self.lengthscale.pow(2))
