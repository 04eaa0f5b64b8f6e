"""Value checks of the functional API's inputs: negative scales, correlations outside [−1, 1] and NaNs
get a clear error naming the argument.

A data-dependent check (``if (x < 0).any()``) cannot run inside :func:`torch.vmap` (the vmapped
ensembles call these functions) or a ``torch.compile`` graph, so it is skipped there: the inputs of
a vmapped or compiled call are those of an eager call checked before.
"""
from __future__ import annotations

import torch

__all__ = ["check_scale", "check_correlation", "CORRELATION_TOLERANCE", "VARIANCE_MAX"]

#: Kernel values may exceed 1 by float rounding (exp of a tiny negative number); beyond this they are wrong.
CORRELATION_TOLERANCE = 1e-4

#: Ceiling on pairwise and reward variances: σ² overflows float32 (3.4e38) once σ > 1.8e19, and
#: inf · 0 = NaN on a diagonal; capped, such a pair's Eq. 9 term is 0 (its difference is drowned).
VARIANCE_MAX = 1e30


def _inspectable(x: torch.Tensor) -> bool:
    if torch.compiler.is_compiling():
        return False
    return not torch._C._functorch.is_functorch_wrapped_tensor(x)


def check_scale(name: str, x: torch.Tensor) -> None:
    """``x`` (a standard deviation) must be ≥ 0 and not NaN."""
    if _inspectable(x) and not bool((x >= 0).all()):  # False for NaN too
        bad = x[~(x >= 0)].flatten()[:3].tolist()
        raise ValueError(f"{name} must be a non-negative standard deviation; got values such as {bad}")


def check_correlation(name: str, x: torch.Tensor) -> None:
    """``x`` (kernel correlations) must lie in [−1, 1] (up to :data:`CORRELATION_TOLERANCE`) and not be NaN."""
    if _inspectable(x) and not bool((x.abs() <= 1.0 + CORRELATION_TOLERANCE).all()):
        bad = x[~(x.abs() <= 1.0 + CORRELATION_TOLERANCE)].flatten()[:3].tolist()
        raise ValueError(f"{name} must be correlations in [-1, 1]; got values such as {bad}")
